"""moomins.init: everything before the optimisation — instance masks and initial values.

Segmentation (registry ``SEGMENTERS``, :mod:`.segmentation`): ``gt``, ``files``
(:mod:`.mask_files`), ``classical`` (:mod:`.classical`), ``sam3`` (:mod:`.sam3`).

Scene initialisers (registry ``INITIALISERS``; each returns an :class:`.base.Initialisation`):
``gt_noise`` (:mod:`.gt_noise`), ``sfm`` and ``sfm_plain`` (:mod:`.sfm`), built from
:mod:`.features` (crop SIFT, simulated views, colour layouts), :mod:`.matching` (appearance-gated
matching), :mod:`.colmap` (database and mapper), :mod:`.model` (the SfM state and bundle
adjustment), :mod:`.flip` (depth-flip evidence), :mod:`.pnp` (registration by 2D-3D matching),
:mod:`.merge` (models sharing instances), :mod:`.guess` (poses for the rest), :mod:`.scale`
(metric priors), :mod:`.plain` (COLMAP's own pipeline, the baseline) and :mod:`.report`.
"""
