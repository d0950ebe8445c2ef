"""moomins.init: everything before the optimisation — instance masks and initial values.

- :mod:`.segmentation`: the segmenters (registry ``SEGMENTERS``) and ``segment()``: ``gt``,
  ``files`` (:mod:`.segmentation.files`), ``classical`` (:mod:`.segmentation.classical`) and
  ``sam3`` (:mod:`.segmentation.sam3`), their masks made disjoint (:mod:`.segmentation.segmenters`).
- :mod:`.sfm`: the structure-from-motion initialisers ``sfm`` (:mod:`.sfm.initialiser`) and
  ``sfm_plain`` (:mod:`.sfm.colmap_baseline`) and their steps (features, matching, COLMAP,
  the reconstruction and its bundle adjustment, depth flip, PnP, merging, poses for the
  unregistered instances, metric scale, report; the package docstring maps them).
- :mod:`.priors`: ``gt_noise`` (:mod:`.priors.gt_noise`, noisy ground truth and a sphere) and
  the visual hull (:mod:`.priors.visual_hull`), a geometry carved from the masks.
- :mod:`.base`: :class:`~.base.Initialisation`, what every scene initialiser (registry
  ``INITIALISERS``) returns.
- :mod:`.colour`: the colour conversions (Lab, 8-bit RGB) the segmenters and the SfM
  initialisers share.
"""
