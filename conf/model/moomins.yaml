# The MooMIns model (Sec. 4 of the paper). Step counts below are for `reference_steps`
# training steps (2DGS's 30k) and are scaled by trainer.max_steps / reference_steps unless
# `schedule_scale` is set explicitly.
reference_steps: 30000
schedule_scale: auto       # auto | a number

surfels:
  count: 2000              # surfels of a sphere initialisation
  albedo: 0.2              # Spherical Voronoi's initial raw albedo (sphere initialisation)
  albedo_init: constant    # constant (the value above) | project (photo colours through the initial poses)
  geometry: init           # init (the initialiser's: sphere / points) | hull (carved from the masks
                           # when the coarse phase ends; needs coarse_to_fine.translation_only)
  hull_resolution: 64
  hull_min_fraction: 0.85  # a voxel stays where this fraction of the instances sees it in their mask
  hull_opacity: 0.5
  opacity: 0.1             # 2DGS's initial opacity
  roughness: 0.5

instance_dropout: 0.6      # r_j
gaussian_dropout: 0.3      # r_i
background: random         # random | black | white
shape_start_fraction: 0.0  # the surfels' shape (means, rotations, scales, opacities) is held fixed
                           # for this fraction of the run while poses and albedo fit (0: the paper)
mask_band_px: 1            # L_m ignores this many px on both sides of mask boundaries (0: the paper)
coarse_to_fine:            # blur images and masks at first (0: the paper); see losses.coarse_to_fine_sigma
  sigma_rel: 0.15          # initial blur = this x the typical instance size in pixels
  until_fraction: 0.3      # ... gone at this fraction of the run
  translation_only: false  # while blurred, only translations move (then the albedo is re-painted
                           # when surfels.albedo_init=project)
diffuse_warmup_steps: 700  # Spherical Voronoi: diffuse only at first
normal_depth: median       # the depth L_n differentiates (2DGS uses median for objects)

loss:
  lambda_ssim: 0.2
  weights: {mask: 1.0, normal: 0.05, distortion: 1000.0}   # beta, gamma, delta
  start: {mask: 0, normal: 7000, distortion: 3000}

lr:
  means: 1.6e-4            # x canonical extent, decaying to means_final
  means_final: 1.6e-6
  quats: 1.0e-3
  log_scales: 5.0e-3
  opacity_logits: 0.05
  albedo: 2.5e-3
  roughness_logits: 6.0e-3
  pose_rotation: 1.0e-3    # decaying to 1e-5 over the run (Sec. 4.4)
  pose_rotation_final: 1.0e-5
  pose_translation: 1.0e-3 # in units of the median camera distance, see models/poses.py
  pose_translation_final: 1.0e-5

illumination:
  use_far: true
  use_near: true
