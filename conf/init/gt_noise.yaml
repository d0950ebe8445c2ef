# Ground-truth poses perturbed by exactly rot_deg degrees (random axes) and exactly trans
# scene units (random directions); sphere geometry. The keys, their defaults (the paper's XYZ
# protocol: 5 deg / 30 mm; a sphere of the silhouettes' radius) and what each does:
# moomins/init/priors/gt_noise.py::GtNoiseOptions.
defaults:
  - base_gt_noise
  - _self_

name: gt_noise
