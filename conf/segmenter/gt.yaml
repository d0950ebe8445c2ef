# Use the masks the scene reader loaded (ground truth for BOP and synthetic scenes); no key but
# the name (moomins/init/segmentation/segmenters.py::GtOptions).
defaults:
  - base_gt
  - _self_

name: gt
