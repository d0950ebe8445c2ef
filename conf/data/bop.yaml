# A BOP scene folder (single-sensor or XYZ-IBD multi-sensor layout).
reader: bop
scene_dir: ???
image_id: 0
obj_id: 1
sensor: auto          # auto | single | xyz
visib_fract_min: 0.0  # instances less visible than this are left out
models_dir: null      # null: scene_dir/models, then the dataset's models folder
masks: gt             # masks from mask/ (amodal) + mask_visib/ (visible)
downscale: 1          # integer factor; K is scaled with the pixel-centre convention
