# Zero-shot initialisation from the masked instances (moomins/init/sfm/initialiser.py): keypoints of
# upsampled instance crops, matches gated by the colour layout around each keypoint,
# COLMAP mapping keeping every model, depth flips resolved by visibility, PnP registration
# and model merging, best guesses (flagged) for the rest.
# The keys and their types: moomins/configs/initialisation.py (base_sfm); the values are here.
defaults:
  - base_sfm
  - _self_

name: sfm
features:                 # moomins/init/sfm/features.py
  target_size: 150.0      # object size (px) after upsampling the crop
  max_upsample: 6.0
  contrast: 0.015         # SIFT contrastThreshold (upsampled crops are smooth)
  edge: 10.0
  layers: 3
  erode_px: 1.5           # keypoints closer to the silhouette are dropped (full-frame px)
  colour_radius: 1.5
  max_keypoints: 2000
  context_object: 0.2     # half-width of the colour-layout grid, fraction of the object size
  context_radius: 0.0     # ... or at least this many keypoint sizes
  context_grid: 4         # 4x4 grid
  tilt: 2.0               # affine-simulated views stretched by this factor (1.0: none) ...
  tilt_angles: 4          # ... along this many directions, so that faces inclined by ~60 deg
  tilt_max_keypoints: 250 #     match the same faces seen frontally in other instances
  duplicate_px: 1.0       # keypoints of different views this close are one location
matching:                 # moomins/init/sfm/matching.py
  ratio: 0.9
  mutual: true
  context_max: 10.0       # RMS chroma difference of the colour layouts (Lab units); null: off
  colour_max: null        # mean colour at the keypoint (Lab units); null: off
  min_matches: 8
  duplicate_px: 1.0
mapper:                   # moomins/init/sfm/colmap.py (each change documented there)
  min_model_size: 3
  init_min_num_inliers: 30
  abs_pose_min_num_inliers: 12
  min_num_matches: 8
  init_min_tri_angle: 16.0
  ignore_two_view_tracks: false
mapper_runs: 6            # mapping runs (seeds seed, seed+1, ...) until one passes ...
stop_quality: 0.95        # ... the visibility test: max(front, 1 - front) of its largest model
flip:
  margin: 0.1             # |front fraction - 0.5| above this decides by visibility
pnp:                      # moomins/init/sfm/pnp.py
  ratio: 0.85
  context_max: 10.0
  max_error: 3.0
  min_inliers: 15
  min_inlier_ratio: 0.2
  max_rounds: 4
  filter_error: 3.0
merge: true               # merge the other COLMAP models through shared instances
min_points: 50            # fewer points: sphere geometry instead
metric_scale:             # one optional prior (mm); none: SfM units, Sim(3) evaluation
  object_diameter: null
  plane_distance: null
work_dir: null            # temporary COLMAP files (null: the system's temp folder)
