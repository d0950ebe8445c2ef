# Exactly the paper's model and schedule (Sec. 4.4; 2DGS's and Spherical Voronoi's numbers where
# the paper keeps them): no mask-boundary band, no coarse-to-fine blur, no translation-only phase,
# no painted albedo, object and poses optimised jointly from step 0, pose rates 1e-3 decaying to
# 1e-5, instance dropout 60 %, Gaussian dropout 30 %, L_d from step 3000 and L_n from step 7000 of
# 30 000 (scaled to trainer.max_steps), diffuse-only for the first 700 steps. Run it at the
# paper's 30k steps (e.g. +experiment=xyz1_gpu); moomins' additions are in the default model.
# Every value is pinned here (not inherited from the schema's defaults, which are moomins' own).
defaults:
  - base_model
  - _self_

reference_steps: 30000
schedule_scale: auto
surfels:
  count: 2000
  opacity: 0.1
  albedo: 0.2
  roughness: 0.5
  albedo_init: constant
  geometry: init
mask_band_px: 0
normal_depth: median
shape_start_fraction: 0.0
pose_start_fraction: 0.0
lr_anneal_fraction: 0.0
centre_on_masks: false
coarse_to_fine:
  sigma_rel: 0.0
  translation_only: false
lr:
  means: 1.6e-4
  means_final: 1.6e-6
  quats: 1.0e-3
  log_scales: 5.0e-3
  opacity_logits: 0.05
  albedo: 2.5e-3
  roughness_logits: 6.0e-3
  pose_rotation: 1.0e-3
  pose_rotation_final: 1.0e-5
  pose_translation: 1.0e-3
  pose_translation_final: 1.0e-5
instance_dropout: 0.6
gaussian_dropout: 0.3
gaussian_dropout_until_fraction: 1.0
background: random
loss:
  lambda_ssim: 0.2
  weights: {photometric: 1.0, mask: 1.0, normal: 0.05, distortion: 1000.0}
  start: {photometric: 0, mask: 0, normal: 7000, distortion: 3000}
diffuse_warmup_steps: 700
