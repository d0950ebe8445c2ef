"""moomins: 3D reconstruction and 6D poses of many identical objects from ONE calibrated image.

An implementation of MooMIns (Langendörfer, Hillemann, Ulrich, BMVC): 2D Gaussian surfels of one
canonical object are placed at every instance's pose and rendered from the single fixed camera;
object, poses and light are optimised together against the photo.
"""

__version__ = "0.1.0"
