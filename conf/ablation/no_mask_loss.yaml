# @package _global_
# Table 4 row 'w/o L_m': no mask loss (beta = 0).
model:
  loss:
    weights:
      mask: 0.0
