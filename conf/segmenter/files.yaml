# Masks from files: a folder of PNGs (one per instance), a label PNG (0 = background) or a
# COCO JSON (RLE or polygons). See moomins/init/segmentation/files.py.
# The keys and their types: moomins/configs/initialisation.py (base_files); the values are here.
defaults:
  - base_files
  - _self_

name: files
path: ???        # folder | labels.png | masks.json
amodal: null     # optional amodal masks, same format and order
image_id: null   # COCO: keep only the annotations of this image_id
