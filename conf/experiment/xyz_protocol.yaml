# @package _global_
# The paper's XYZ protocol alone (Sec. 4.3, Table 2 rows XYZ1-5), for any scene with GT: the
# ground-truth poses perturbed by exactly 5 deg and 30 mm (random axes and directions), the geometry
# a sphere of r = 70 mm ("approximately the mean size of the objects"), masks from the GT (visible
# and amodal). SE(3) scale is known; the evaluation still aligns by Sim(3), as evo does for the
# paper's numbers. Sized for a CPU: 800 steps of model=staged, the default model until issue 11 made
# it model=unscaled: the ablation and sweep tables of docs/results/xyz_synth_cpu were made with
# staged, and these experiments keep it until those tables are made again; each experiment's _gpu
# variant runs the paper's schedule (xyz_gpu.yaml). It sets only the protocol, so it composes
# with a scene: python -m moomins.train +experiment=xyz_protocol data=bop data.scene_dir=DIR
defaults:
  - override /model: staged
  - override /init: gt_noise
  - override /segmenter: gt

init:
  rot_deg: 5.0
  trans: 30.0
  trans_rel: null
  radius: 70.0
  radius_scale: 1.0
trainer:
  max_steps: 800
