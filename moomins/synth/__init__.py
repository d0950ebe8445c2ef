"""moomins.synth: the synthetic scene generator (Mitsuba 3, CPU) writing BOP scenes.

``python -m moomins.synth object=die|metal|box instances=N width=W height=H seed=S out=DIR``
or, from Python, :func:`generate_scene`; ``python -m moomins.synth.sets NAME out=DIR`` renders
the named dev/test scene sets (:mod:`moomins.synth.sets`). Independent of the method: it
imports nothing of moomins but the error types (and its own modules); Mitsuba is imported
only when rendering.
"""

from moomins.synth.generate import generate_scene
from moomins.synth.objects import OBJECTS

__all__ = ["generate_scene", "OBJECTS"]
