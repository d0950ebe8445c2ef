# A scene made by moomins.synth, generated into a cache folder the first time and reused.
reader: synthetic
object: die           # die | metal | box
instances: 20
width: 320
height: 240
seed: 0
cache_dir: null       # null: $MOOMINS_CACHE/synthetic, else ~/.cache/moomins/synthetic
image_id: 0
obj_id: 1
visib_fract_min: 0.0
downscale: 1
options: {}           # extra generator options (spp, camera distance, tilt, lighting)
