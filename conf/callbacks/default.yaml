# Callbacks of a run.
evaluation:
  every_n_steps: 100   # MRE/MTE logged every this many steps (0: only at the start and end)

# Adaptive density control (moomins/callbacks/density.py). Step counts are 2DGS's for
# reference_steps (30k) and scale with trainer.max_steps like the model's schedule.
adc:
  mode: multi_instance     # multi_instance (Eq. tau_new) | standard (Eq. tresh on the composed image) | off
  grad_threshold: 0.0002   # tau on the mean NDC positional gradient
  densify_from: 500
  densify_until: 15000
  densify_every: 100
  reset_every: 3000        # opacity reset interval
  reference_steps: ${model.reference_steps}
  schedule_scale: ${model.schedule_scale}
  min_interval: 10         # the scaled densify interval never drops below this
  reset_pause: 100         # no densification this many steps after a reset (not scaled: opacity lr is per step)
  min_reset_every: 200     # the scaled reset interval never drops below this
  clone_scale: 0.01        # x extent: clone at or below, split above
  prune_opacity: 0.05
  reset_opacity: 0.01
  prune_world_scale: 0.1   # x extent, after the first reset
  prune_screen_px: 20      # screen radius, after the first reset
  max_surfels: 20000       # growth cap (CPU runs stay bounded)

# Robust instance removal (moomins/callbacks/instance_removal.py, Eq. robust median).
instance_removal:
  enabled: true
  at_fractions: [0.5, 0.7, 0.9]   # checks at these fractions of trainer.max_steps
  steps: []                       # and at these absolute steps
  every_n_steps: 0                # and every this many steps (0: off)
  threshold_sigma: 2.0
  max_fraction: 0.2               # of ALL instances, over the whole run

# Mesh of the canonical object and Chamfer distance (moomins/callbacks/mesh_eval.py).
mesh_eval:
  enabled: true
  stages: [init, final]    # mesh_init.ply, mesh.ply
  icp: true                # refine the pose alignment by similarity ICP before d_c
  icp_scale_range: [0.5, 2.0]  # reject an ICP whose scale leaves this range (x the start's)
  opaque_init: true        # "init" mesh of the surfels made opaque (they start at opacity 0.1)
  mesh:                    # moomins/eval/mesh.py::MeshOptions; lengths relative to the object radius
    n_views: 64
    resolution: 256
    depth: median          # median | expected
    alpha_threshold: 0.5
    voxels_per_radius: 100
    trunc_voxels: 5
    distance_factor: 3.0
    margin: 1.1
    fill: 0.95
    keep_largest: true

# TensorBoard images (moomins/callbacks/image_logging.py) and the progress bar.
image_logging:
  enabled: true
  every_n_steps: 500       # 0: only at the end
  log_mesh: true
progress_bar: true         # step, loss, surfels, MRE (needs trainer.enable_progress_bar)
