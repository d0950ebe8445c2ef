# @package _global_
# Table 4 row 'w/o U_far': no far-field (environment) illumination.
model:
  illumination:
    use_far: false
