# Offline instance segmentation of objects on a plain support (no learned weights):
# robust background colour field, shadow rejection, morphology, convex completion,
# watershed for touching instances, fragments rejected. See moomins/init/segmentation/classical.py;
# the keys, their defaults and what each does: its ClassicalOptions.
defaults:
  - base_classical
  - _self_

name: classical
