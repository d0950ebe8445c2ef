# @package _global_
# Table 4 row 'w/o rand bg': a black background instead of a random colour per step.
model:
  background: black
