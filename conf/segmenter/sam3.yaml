# SAM 3 prompted with a text description of the object (the paper's segmentation), from a
# local checkpoint (nothing is downloaded). Needs the `sam3` package, segmenter.prompt and
# segmenter.checkpoint. The keys, their defaults and what each does:
# moomins/init/segmentation/sam3.py::Sam3Options.
defaults:
  - base_sam3
  - _self_

name: sam3
