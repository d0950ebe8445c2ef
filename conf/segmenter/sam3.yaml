# SAM 3 prompted with a text description of the object (the paper's segmentation), from a
# local checkpoint (nothing is downloaded). Needs the `sam3` package.
# The keys and their types: moomins/configs/initialisation.py (base_sam3); the values are here.
defaults:
  - base_sam3
  - _self_

name: sam3
prompt: ???          # e.g. "a twelve-sided die"
checkpoint: ???      # path to the SAM 3 checkpoint file
device: auto         # auto | cpu | cuda
confidence: 0.5      # SAM 3 detection score threshold
min_pixels: 20       # masks smaller than this are fragments
