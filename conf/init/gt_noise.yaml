# Ground-truth poses perturbed by exactly rot_deg degrees (random axes) and exactly trans
# scene units (random directions); sphere geometry. The paper's XYZ protocol: 5 deg / 30 mm.
name: gt_noise
rot_deg: 5.0
trans: 30.0
trans_rel: null   # if set: trans = trans_rel x the median camera distance (overrides trans)
radius: null      # sphere radius; null: half the GT model's diameter
