"""Starting values that do not come from structure from motion.

- :mod:`.gt_noise`: ``init=gt_noise`` (registry ``INITIALISERS``), ground-truth poses perturbed
  by exact amounts and a sphere, the paper's protocol for XYZ1-5 and its convergence study;
- :mod:`.visual_hull`: the canonical object's visual hull carved from the instances' masks at
  their poses, a starting geometry closer to the object than a sphere.
"""
