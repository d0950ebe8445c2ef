# Callbacks of a run.
evaluation:
  every_n_steps: 100   # MRE/MTE logged every this many steps (0: only at the start and end)
