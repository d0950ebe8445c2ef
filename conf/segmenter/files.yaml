# Masks from files: a folder of PNGs (one per instance), a label PNG (0 = background) or a
# COCO JSON (RLE or polygons), given by segmenter.path (required). See
# moomins/init/segmentation/files.py; the keys, their defaults and what each does: its FilesOptions.
defaults:
  - base_files
  - _self_

name: files
