# The paper's SfM step as COLMAP runs it (moomins/init/sfm/colmap_baseline.py): J masked full images, one
# shared PINHOLE camera with fixed K, COLMAP SIFT, exhaustive matching, incremental mapping,
# the largest model. Changed from COLMAP's defaults: fixed intrinsics (focal length,
# principal point, extra parameters not refined), one camera, one thread and the run's seed.
# The keys and their types: moomins/configs/initialisation.py (base_sfm_plain); the values are here.
defaults:
  - base_sfm_plain
  - _self_

name: sfm_plain
sift: {}                  # COLMAP SiftExtractionOptions overrides, e.g. {peak_threshold: 0.002}
mapper: {}                # IncrementalMapper/Triangulator/Pipeline overrides, e.g. the relaxed
                          # variant {init_min_num_inliers: 50, abs_pose_min_num_inliers: 15,
                          # ignore_two_view_tracks: false}
min_model_size: 10        # COLMAP's default
min_points: 50
metric_scale:
  object_diameter: null
  plane_distance: null
work_dir: null
