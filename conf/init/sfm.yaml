# Zero-shot initialisation from the masked instances (moomins/init/sfm/initialiser.py): keypoints of
# upsampled instance crops, matches gated by the colour layout around each keypoint,
# COLMAP mapping keeping every model, depth flips resolved by visibility, the planar path for
# objects resting on a face (homographies), PnP registration and model merging, best guesses
# (flagged) for the rest.
# The keys, their defaults and what each does: moomins/init/sfm/initialiser.py::SfmOptions and
# the classes of its sections (features: features.py::SiftOptions, matching: matching.py::MatchOptions,
# mapper: colmap.py::MapperSettings, flip: depth_flip.py::FlipOptions, pnp: pnp.py::PnPOptions,
# planar: planar.py::PlanarOptions,
# metric_scale: metric_scale.py::MetricScaleOptions; min_points, work_dir: config.py::SfmBaseOptions).
defaults:
  - base_sfm
  - _self_

name: sfm
