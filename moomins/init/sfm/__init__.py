"""Structure from motion on the instances: ``init=sfm`` and ``init=sfm_plain``.

The object and every instance's pose from the masked instances alone. The SfM "cameras" are the
virtual cameras of the instances: the reconstruction's frame is the object frame, and camera
j's ``cam_from_world`` is T_c_o,j. Both initialisers return a pose for EVERY instance of the
scene (in mask order), a coloured point cloud in the object frame (centred on the object: the
midpoint of the cloud's 5-95 % extent) or a sphere when the cloud is too sparse, in SfM units
or, with a metric prior, in mm.

The initialisers (registry ``INITIALISERS``):

- :mod:`.initialiser`: ``sfm``, the paper's step made robust (its docstring lists the steps);
- :mod:`.colmap_baseline`: ``sfm_plain``, COLMAP's own pipeline on the J masked full images,
  largest model, no flip handling; the paper's baseline.

Their parts:

- :mod:`.config`: the options both initialisers share, and the scene's preconditions (each
  ``init.*`` section is the options class of the module that reads it: ``features`` →
  :class:`~.features.SiftOptions`, ``matching``, ``mapper``, ``flip``, ``pnp``, ``planar``,
  ``metric_scale``);
- :mod:`.features`: SIFT on upsampled instance crops, affine-simulated views, colour layouts;
- :mod:`.matching`: pairwise matching gated by the colour layout before any geometry;
- :mod:`.colmap`: the COLMAP database and incremental mapper, with the options it changes;
- :mod:`.reconstruction`: the SfM state (:class:`~.reconstruction.SfMModel`), projection,
  bundle adjustment and the bridge to pycolmap;
- :mod:`.depth_flip`: the depth-flip (mirror) ambiguity of weak perspective and its evidence;
- :mod:`.planar`: the planar path, instances resting on a face posed from the homographies
  between their matches; :mod:`.rotation_graph` chains them (spanning tree, rotation
  averaging), :mod:`.plane_adjust` adjusts a group's poses with its points on the face plane;
- :mod:`.pnp`: registering more instances by 2D-3D matching and absolute pose;
- :mod:`.merge`: merging models through the instances they share;
- :mod:`.unregistered`: best-guess poses for the instances no model registered;
- :mod:`.metric_scale`: an optional metric prior (object diameter or support-plane distance);
- :mod:`.finish`: the common ending (recentre, guesses, scale, geometry);
- :mod:`.report`: timings, and the initial poses' errors against ground truth.
"""
