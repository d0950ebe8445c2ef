# Lightning Trainer arguments (manual optimisation: one optimiser step per training step).
max_steps: 3000
accelerator: auto
devices: 1
log_every_n_steps: 10
enable_progress_bar: true
deterministic: false
