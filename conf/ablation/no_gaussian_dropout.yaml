# @package _global_
# Table 4 row 'r_i = 0 %': no Gaussian (surfel) dropout.
model:
  gaussian_dropout: 0.0
