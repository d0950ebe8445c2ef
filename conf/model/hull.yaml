# For piles of untextured or reflective parts (metal nuts, bushings): the paper's joint schedule
# with moomins' defaults (model=moomins), a translation-only coarse phase, and at its end the
# canonical surfels replaced by surfels on the visual hull carved from the amodal masks through
# the corrected poses (moomins/models/reinitialisers.py::HullBuilder). Where the sphere of the
# default model carries no shape (a pose phase on a sphere turns the instances by what its painted
# texture fits, and a nut's reflections are not a texture), the hull gives the shape the rotations
# are seen through from the start. Not for textured objects: on dice it is worse than the default.
# Measured (issue 11; this 2-core AVX2 machine; from GT + 5 deg / 30 mm): see the issue note's table.
defaults:
  - moomins
  - _self_

surfels:
  geometry: hull
coarse_to_fine:
  translation_only: true
