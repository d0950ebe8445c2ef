"""The segmenters: a scene (with or without masks) → the same scene with instance masks.

Every segmenter is ``f(scene, cfg) -> MultiInstanceScene`` registered in ``SEGMENTERS``:

- ``gt``: keep the masks the reader loaded (ground truth for BOP and synthetic scenes);
- ``files``: masks from ``cfg.path`` (a PNG per instance, a label image or COCO RLE/polygon
  JSON; see :mod:`.files`), optional ``cfg.amodal`` in the same format;
- ``classical``: offline segmentation of objects on a plain support (:mod:`.classical`);
- ``sam3``: SAM 3 prompted with ``cfg.prompt`` from the local ``cfg.checkpoint`` (:mod:`.sam3`).

The returned scene has new masks (``scene.with_masks``, which drops GT poses: the instances are
in another order). Amodal masks equal the visible ones unless given. Overlapping masks are made
disjoint (a pixel goes to the mask of higher score, or the smaller mask) and empty ones
dropped. Instance ids: ``classical`` numbers its instances 0..J-1 in raster order of their
centroids (top to bottom, then left to right); ``files`` keeps the files' ids (file position,
label value, COCO ``id``); ``sam3`` numbers by descending score. Evaluation matches the new
masks to the GT ones by IoU against the ORIGINAL scene (:func:`moomins.eval.correspondence.match_by_iou`).

The report of a run (what was found, fragments rejected, overlaps resolved) is returned by
:func:`segment` (:mod:`.segmenters`) and appended, one line, to the scene's ``notes``.
"""

from moomins.init.segmentation.segmenters import segment

__all__ = ["segment"]
