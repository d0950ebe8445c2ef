# @package _global_
# Table 4 row 'w/o U_near': no near-field illumination.
model:
  illumination:
    use_near: false
