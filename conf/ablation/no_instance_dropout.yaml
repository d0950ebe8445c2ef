# @package _global_
# Table 4 row 'r_j = 0 %': every instance is drawn in every step.
model:
  instance_dropout: 0.0
