# @package _global_
# The fixed-point study of issue 11 (is the loss's minimum at the truth?), on any scene with GT:
# from the GT poses, the object fits for the first half of the run with the poses held at the GT, then
# the poses are released at the model's STARTING pose rates, without decay, for the second half.
# Where the poses end (metrics.json's MRE/MTE) is the drift of the loss's minimum plus the
# jitter of the pose rate under instance and Gaussian dropout. A test runs it on a tiny scene
# (tests/test_fixed_point.py); the demo's numbers are in issue 11's note.
# It sets only the protocol, so it composes with a scene's experiment (listed after it):
#   python -m moomins.train "+experiment=[demo,fixed_point]"
#   python -m moomins.train +experiment=fixed_point data=bop data.scene_dir=DIR

tag: fixed_point
init:
  rot_deg: 0.0
  trans: 0.0
  trans_rel: 0.0
model:
  pose_start_fraction: 0.5
  shape_start_fraction: 0.0  # the object fits (shape and texture) while the poses are held
  coarse_to_fine:
    translation_only: false  # nothing would move in a translation-only phase with held poses
  lr:
    pose_rotation_final: ${model.lr.pose_rotation}
    pose_translation_final: ${model.lr.pose_translation}
trainer:
  max_steps: 600
