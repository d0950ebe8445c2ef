"""Lightning callbacks of a MooMIns run: evaluation (poses, and the mesh with its Chamfer
distance), TensorBoard images and the progress bar. They observe the model; what changes it
between steps (density control, instance removal) is in :mod:`moomins.strategy`, called by the
training step. ``moomins.build.build_callbacks`` makes them from the ``callbacks`` config group.
"""

from moomins.callbacks.evaluation import EvaluationCallback, PoseEvaluator
from moomins.callbacks.image_logging import ImageLogging
from moomins.callbacks.mesh_eval import MeshEvaluator
from moomins.callbacks.progress import MooMInsProgressBar

__all__ = ["EvaluationCallback", "PoseEvaluator", "MeshEvaluator", "ImageLogging", "MooMInsProgressBar"]
