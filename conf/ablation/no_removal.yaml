# @package _global_
# Table 4 row 'w/o sigma_r': no robust instance removal.
callbacks:
  instance_removal:
    enabled: false
