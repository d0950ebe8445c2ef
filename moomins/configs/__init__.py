"""Structured configs: one dataclass per Hydra config group, the only home of its defaults.

| module | holds |
| --- | --- |
| ``model`` | :class:`ModelConfig` (group ``model``) |
| ``callbacks`` | ADC, instance removal, evaluation, mesh evaluation, image logging (group ``callbacks``) |
| ``data`` | one schema per scene reader (group ``data``): the readers' options classes |
| ``initialisation`` | one schema per option of groups ``init`` and ``segmenter``: :mod:`moomins.init`'s options classes |
| ``run`` | groups ``rasterizer`` and ``trainer``, and the top level :class:`TrainConfig` |
| ``store`` | registration in Hydra's ConfigStore, and the checks of a composed config |
"""
