# The paper's SfM step as COLMAP runs it (moomins/init/sfm/colmap_baseline.py): J masked full images, one
# shared PINHOLE camera with fixed K, COLMAP SIFT, exhaustive matching, incremental mapping,
# the largest model. Changed from COLMAP's defaults: fixed intrinsics (focal length,
# principal point, extra parameters not refined), one camera, one thread and the run's seed.
# The keys, their defaults and what each does: moomins/init/sfm/colmap_baseline.py::SfmPlainOptions
# (min_points, metric_scale, work_dir: moomins/init/sfm/config.py::SfmBaseOptions).
defaults:
  - base_sfm_plain
  - _self_

name: sfm_plain
