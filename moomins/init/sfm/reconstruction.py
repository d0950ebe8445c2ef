"""An SfM model of the canonical object seen by the instances' virtual cameras, and its solver.

The state lives in numpy (:class:`SfMModel`); pycolmap is used as a solver only: a model is
turned into a ``pycolmap.Reconstruction`` for bundle adjustment and read back. Conventions:

- The reconstruction's world frame is the OBJECT frame. Instance j's virtual camera has the
  pose ``cam_from_world`` = T_c_o,j (R_j, t_j): it maps object points into the real camera.
- Keypoints are in OpenCV pixel coordinates (centre of pixel (u, v) at (u, v)); COLMAP puts
  the centre of the first pixel at (0.5, 0.5), so both the keypoints and the principal point
  are shifted by +0.5 when they enter pycolmap (the projection is unchanged by the shift).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from moomins.init.sfm.features import InstanceFeatures

COLMAP_OFFSET = 0.5


@dataclass
class SfMModel:
    """Registered instances, 3D points and their observations. P points, O observations.

    R, t: instance index j → (3, 3) rotation and (3,) translation of T_c_o,j (SfM units).
    points (P, 3) object-frame points; colours (P, 3) float in [0, 1] or None.
    obs_point, obs_instance, obs_keypoint (O,) int: observation o sees point obs_point[o] at
    keypoint obs_keypoint[o] of instance obs_instance[o].
    source: where the model came from ("colmap model 2", "merged", ...).
    """

    R: dict[int, np.ndarray]
    t: dict[int, np.ndarray]
    points: np.ndarray
    obs_point: np.ndarray
    obs_instance: np.ndarray
    obs_keypoint: np.ndarray
    colours: np.ndarray | None = None
    source: str = ""
    flags: dict[int, str] = field(default_factory=dict)

    @property
    def instances(self) -> list[int]:
        return sorted(self.R)

    @property
    def num_points(self) -> int:
        return int(len(self.points))

    def copy(self) -> "SfMModel":
        return replace(self, R={j: r.copy() for j, r in self.R.items()},
                       t={j: v.copy() for j, v in self.t.items()}, points=self.points.copy(),
                       obs_point=self.obs_point.copy(), obs_instance=self.obs_instance.copy(),
                       obs_keypoint=self.obs_keypoint.copy(),
                       colours=None if self.colours is None else self.colours.copy(),
                       flags=dict(self.flags))

    def camera_centre(self, j: int) -> np.ndarray:
        """Instance j's virtual camera centre in the object frame."""
        return -self.R[j].T @ self.t[j]

    def keep_points(self, keep: np.ndarray) -> "SfMModel":
        """The model with only the points ``keep`` (bool (P,)) and their observations."""
        index = np.cumsum(keep) - 1
        obs = keep[self.obs_point]
        return replace(self, points=self.points[keep],
                       colours=None if self.colours is None else self.colours[keep],
                       obs_point=index[self.obs_point[obs]], obs_instance=self.obs_instance[obs],
                       obs_keypoint=self.obs_keypoint[obs])

    def keep_observations(self, keep: np.ndarray) -> "SfMModel":
        """The model with only the observations ``keep`` (bool (O,)); points left with fewer
        than two observations are removed."""
        model = replace(self, obs_point=self.obs_point[keep], obs_instance=self.obs_instance[keep],
                        obs_keypoint=self.obs_keypoint[keep])
        counts = np.bincount(model.obs_point, minlength=model.num_points)
        return model.keep_points(counts >= 2)

    def drop_instances(self, drop: set[int]) -> "SfMModel":
        """The model without the instances ``drop`` (poses and observations)."""
        model = self.copy()
        for j in drop:
            model.R.pop(j, None)
            model.t.pop(j, None)
        return model.keep_observations(~np.isin(model.obs_instance, list(drop)))


def project(K: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and depths (N,) of object points X (N, 3) under T_c_o = (R, t)."""
    cam = X @ R.T + t
    z = cam[:, 2]
    uv = cam[:, :2] / np.where(np.abs(z) < 1e-12, 1e-12, z)[:, None]
    return uv @ K[:2, :2].T + K[:2, 2], z


def reprojection_errors(model: SfMModel, K: np.ndarray, features: list[InstanceFeatures]) -> np.ndarray:
    """(O,) pixel reprojection error of every observation (inf behind the camera)."""
    errors = np.empty(len(model.obs_point))
    for j in np.unique(model.obs_instance):
        sel = np.flatnonzero(model.obs_instance == j)
        uv, z = project(K, model.R[j], model.t[j], model.points[model.obs_point[sel]])
        e = np.linalg.norm(uv - features[j].xy[model.obs_keypoint[sel]], axis=1)
        errors[sel] = np.where(z > 0, e, np.inf)
    return errors


# ---------------------------------------------------------------------- pycolmap bridge
def pose_arrays(pose: Any) -> tuple[np.ndarray, np.ndarray]:
    """(R (3,3), t (3,)) float64 of a ``pycolmap.Rigid3d`` (a ``cam_from_world``: T_c_o)."""
    return np.asarray(pose.rotation.matrix(), np.float64), np.asarray(pose.translation, np.float64)


def instance_name(j: int) -> str:
    """The image name of instance j in COLMAP's database and reconstructions."""
    return f"instance_{j:05d}"


def colmap_camera(K: np.ndarray, width: int, height: int):
    """The shared PINHOLE camera (intrinsics fixed: the photo is calibrated)."""
    import pycolmap

    return pycolmap.Camera(model="PINHOLE", width=int(width), height=int(height),
                           params=[K[0, 0], K[1, 1], K[0, 2] + COLMAP_OFFSET, K[1, 2] + COLMAP_OFFSET])


def from_reconstruction(reconstruction, instance_of_name: dict[str, int], source: str) -> SfMModel:
    """An :class:`SfMModel` from a pycolmap reconstruction whose image names map to instances."""
    R, t = {}, {}
    image_instance = {}
    for image_id, image in reconstruction.images.items():
        if not image.has_pose:
            continue
        j = instance_of_name[image.name]
        pose = image.cam_from_world()
        R[j], t[j] = pose_arrays(pose)
        image_instance[image_id] = j
    points, colours, op, oi, ok = [], [], [], [], []
    for p_index, (point_id, point) in enumerate(reconstruction.points3D.items()):
        points.append(point.xyz)
        colours.append(np.asarray(point.color, np.float64) / 255.0)
        for element in point.track.elements:
            op.append(p_index)
            oi.append(image_instance[element.image_id])
            ok.append(element.point2D_idx)
    return SfMModel(R=R, t=t, points=np.asarray(points, np.float64).reshape(-1, 3),
                    obs_point=np.asarray(op, np.int64), obs_instance=np.asarray(oi, np.int64),
                    obs_keypoint=np.asarray(ok, np.int64),
                    colours=np.asarray(colours, np.float64).reshape(-1, 3), source=source)


def to_reconstruction(model: SfMModel, K: np.ndarray, width: int, height: int,
                      features: list[InstanceFeatures]):
    """A pycolmap reconstruction of ``model`` (one trivial rig/frame per instance)."""
    import pycolmap

    reconstruction = pycolmap.Reconstruction()
    camera = colmap_camera(K, width, height)
    camera.camera_id = 1
    reconstruction.add_camera_with_trivial_rig(camera)
    image_id = {}
    for n, j in enumerate(model.instances, start=1):
        xy = features[j].xy + COLMAP_OFFSET
        image = pycolmap.Image(name=instance_name(j), keypoints=xy.astype(np.float64),
                               camera_id=1, image_id=n)
        pose = pycolmap.Rigid3d(np.c_[model.R[j], model.t[j]])
        reconstruction.add_image_with_trivial_frame(image, pose)
        image_id[j] = n
    order = np.argsort(model.obs_point, kind="stable")
    starts = np.searchsorted(model.obs_point[order], np.arange(model.num_points + 1))
    point_ids = []
    for p in range(model.num_points):
        track = pycolmap.Track()
        for o in order[starts[p]:starts[p + 1]]:
            track.add_element(image_id[int(model.obs_instance[o])], int(model.obs_keypoint[o]))
        point_ids.append(reconstruction.add_point3D(model.points[p], track))
    return reconstruction, image_id, point_ids


def bundle_adjust(model: SfMModel, K: np.ndarray, width: int, height: int,
                  features: list[InstanceFeatures], iterations: int = 100,
                  robust_scale: float | None = 2.0) -> SfMModel:
    """Poses and points refined with intrinsics fixed (Cauchy loss of ``robust_scale`` px, or
    squared loss for None). Needs at least two instances; returns a new model."""
    import pycolmap

    if len(model.R) < 2 or model.num_points < 3:
        return model.copy()
    reconstruction, image_id, point_ids = to_reconstruction(model, K, width, height, features)
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = False
    options.refine_principal_point = False
    options.refine_extra_params = False
    options.refine_sensor_from_rig = False
    options.print_summary = False
    options.ceres.solver_options.max_num_iterations = int(iterations)
    options.ceres.solver_options.num_threads = 1
    if robust_scale:
        options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
        options.ceres.loss_function_scale = float(robust_scale)
    pycolmap.bundle_adjustment(reconstruction, options)
    out = model.copy()
    for j, n in image_id.items():
        pose = reconstruction.images[n].cam_from_world()
        out.R[j], out.t[j] = pose_arrays(pose)
    # COLMAP may delete a point during the adjustment (e.g. one that ends behind a camera).
    kept = np.array([reconstruction.exists_point3D(i) for i in point_ids], bool)
    out.points = np.array([reconstruction.points3D[i].xyz if k else out.points[n]
                           for n, (i, k) in enumerate(zip(point_ids, kept))], np.float64).reshape(-1, 3)
    return out if kept.all() else out.keep_points(kept)
