# Ground-truth poses perturbed by exactly rot_deg degrees (random axes) and exactly trans
# scene units (random directions); sphere geometry. The paper's XYZ protocol: 5 deg / 30 mm.
# The keys and their types: moomins/configs/initialisation.py (base_gt_noise); the values are here.
defaults:
  - base_gt_noise
  - _self_

name: gt_noise
rot_deg: 5.0
trans: 30.0
trans_rel: null   # if set: trans = trans_rel x the median camera distance (overrides trans)
radius: silhouette  # sphere radius: a number | diameter (half the GT model's diameter) |
                    # silhouette (its images match the masks' areas; see init/gt_noise.py)
radius_scale: 1.0   # x the radius above (a low-opacity sphere a little inside the silhouette
                    # places the painted texture better; see conf/experiment/demo.yaml)
