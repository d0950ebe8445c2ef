# Offline instance segmentation of objects on a plain support (no learned weights):
# robust background colour field, shadow rejection, morphology, convex completion,
# watershed for touching instances, fragments rejected. See moomins/init/segmentation/classical.py.
# The keys and their types: moomins/configs/initialisation.py (base_classical); the values are here.
defaults:
  - base_classical
  - _self_

name: classical
threshold: 6.0          # robust sigmas from the support colour that make a pixel foreground
shadow_angle: 2.0       # darker pixels within this RGB angle of the support are shadow-like
shadow_darkest: 0.3     # ... unless darker than this fraction of the support's brightness
border: 0.02            # border strip seeding the background fit (fraction of min(H, W))
poly_degree: 2          # background colour field: polynomial degree in (u, v)
open_px: 1.0            # opening radius, px at 640 px width
close_px: 2.0           # closing radius, px at 640 px width
refine_boundary: false  # re-decide silhouette pixels by estimated coverage
split: true             # watershed split of touching instances
split_area: 1.6         # split components larger than this many median areas
split_solidity: 0.88    # ... or less convex than this
min_area: 0.2           # fragments: smaller than this fraction of the median area
max_area: 3.0           # report components larger than this many median areas
min_pixels: 20          # absolute lower bound on an instance's area
