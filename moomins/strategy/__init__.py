"""What the training step does to the model between optimizer steps, as strategies with explicit state.

gsplat's ``strategy/default.py`` is the model: a strategy takes everything it touches as
arguments, keeps its statistics in a typed state object (checkpointed by the system), and
changes parameters and optimizer state only through :mod:`moomins.models.optim_ops`.

| module | holds |
| --- | --- |
| ``density`` | multi-instance adaptive density control (Eq. tau_new), ``DensityStrategy`` |
| ``removal`` | robust instance removal (Eq. robust median), ``RemovalStrategy`` |
| ``depth_search`` | each instance's depth by render and compare (moomins), ``DepthSearchStrategy`` |

The system calls them after every optimizer update in a fixed order (density control, removal,
then the depth search) on the events of :mod:`moomins.schedule`.
"""
