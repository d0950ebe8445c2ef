"""Why ``init=sfm`` fails on a scene: the evidence, measured against the ground truth.

For each BOP scene folder (GT poses, masks and the depth image are read for the evaluation
only), the initialiser's own features and appearance-gated matches (``init.features``,
``init.matching`` of ``init=sfm``) and, per instance, the face it shows the camera (the mesh
face most squarely facing it). Printed per scene:

- **matches**: pairs with matches, their matches, the fraction that is correct (the keypoint's
  depth-image point, moved by the GT poses, lands within ``--tol`` px of its partner), and of
  the wrong ones the fraction that a rotation symmetry of the SHAPE makes correct (print
  symmetry confusion; boxes: the three half turns);
- **planar pairs**: of the pairs with >= ``--min-correct`` correct matches, the fraction whose
  inliers are explained by a homography as well as by an essential matrix (RANSAC inliers
  H >= 0.8 x E, COLMAP's criterion for a planar / degenerate pair), and the fraction COLMAP's
  own two-view verification labels planar;
- **groups**: instances linked by pairs with >= ``--min-correct`` correct matches, the connected
  groups, the faces shown in each, and the pairs that link instances showing different faces;
- **homography poses**: on the same-face pairs, the relative rotation from decomposing the
  RANSAC homography with K (``cv2.decomposeHomographyMat``): the error of the best of its
  solutions, and of the solution kept by the visibility tests (points in front, face normal
  towards both cameras);
- **sfm result**: ``init=sfm``'s (planar path off) registered instances, their errors aligned on them alone, and
  the same errors for the depth-flipped (mirrored) model, per face shown.

    python benchmarks/init_diagnose.py /work/scenes/box/dev /work/scenes/die8/dev [--no-sfm]
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from hydra import compose, initialize_config_dir  # noqa: E402

from benchmarks.init import scene_folders  # noqa: E402
from moomins.datamodules.readers import load_scene  # noqa: E402
from moomins.datamodules.readers.options import to_schema  # noqa: E402
from moomins.eval.poses import pose_errors  # noqa: E402
from moomins.geometry import rotation_angle_deg  # noqa: E402
from moomins.init.sfm.colmap import import_pycolmap  # noqa: E402
from moomins.init.sfm.features import extract_features  # noqa: E402
from moomins.init.sfm.initialiser import SfmOptions  # noqa: E402
from moomins.init.sfm.matching import match_all  # noqa: E402
from moomins.init.sfm.reconstruction import COLMAP_OFFSET, colmap_camera, project  # noqa: E402
from moomins.registry import INITIALISERS  # noqa: E402
from moomins.train import CONFIG_DIR  # noqa: E402

PLANAR_RATIO = 0.8  # COLMAP's max_H_inlier_ratio


def sfm_config(overrides: list[str]):  # noqa: ANN201
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose("train", overrides=["init=sfm", *overrides]).init


def depth_image(folder: Path) -> np.ndarray:
    """(H, W) depth in mm of image 0 (BOP: PNG times depth_scale)."""
    scale = json.loads((folder / "scene_camera.json").read_text())["0"].get("depth_scale", 1.0)
    return cv2.imread(str(folder / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED).astype(np.float64) * scale


def face_normals(mesh) -> np.ndarray:  # noqa: ANN001
    """The object's distinct face directions (F, 3): the mesh's triangle normals, merged."""
    normals = np.asarray(mesh.face_normals)
    areas = np.asarray(mesh.area_faces)
    out: list[np.ndarray] = []
    for n in normals[np.argsort(-areas)]:
        if all(n @ m < 0.99 for m in out):
            out.append(n)
    return np.array(out)


def faces_shown(scene, normals: np.ndarray) -> np.ndarray:  # noqa: ANN001
    """(J,) index of the face whose normal points most directly at the camera."""
    towards = -scene.gt_t / np.linalg.norm(scene.gt_t, axis=1, keepdims=True)  # camera frame
    in_object = np.einsum("jki,jk->ji", scene.gt_R, towards)  # R^T v
    return np.argmax(in_object @ normals.T, axis=1)


def shape_symmetries(scene) -> list[np.ndarray]:  # noqa: ANN001
    """Rotations of the shape that the print breaks: the box's three half turns (else none)."""
    if "box" not in scene.name and "box" not in str(scene.source):
        return []
    return [np.diag(d) for d in ([1.0, -1, -1], [-1.0, 1, -1], [-1.0, -1, 1])]


def transfer(scene, depth: np.ndarray, i: int, j: int, xy: np.ndarray, S: np.ndarray) -> np.ndarray:  # noqa: ANN001
    """Pixels in instance j of instance i's keypoints xy (N, 2) under the GT poses (j's by S)."""
    u, v = np.round(xy[:, 0]).astype(int), np.round(xy[:, 1]).astype(int)
    z = depth[np.clip(v, 0, depth.shape[0] - 1), np.clip(u, 0, depth.shape[1] - 1)]
    rays = np.c_[xy, np.ones(len(xy))] @ np.linalg.inv(scene.K).T
    X_o = (rays * z[:, None] - scene.gt_t[i]) @ scene.gt_R[i]
    uv, _ = project(scene.K, scene.gt_R[j] @ S, scene.gt_t[j], X_o)
    return uv


def pair_geometry(K: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[int, int, np.ndarray | None]:
    """RANSAC inliers of a homography and of an essential matrix (K known), and the homography."""
    if len(a) < 8:
        return 0, 0, None
    H, h_in = cv2.findHomography(a, b, cv2.RANSAC, 2.0)
    E, e_in = cv2.findEssentialMat(a, b, K, method=cv2.RANSAC, prob=0.999, threshold=1.0)
    return (int(h_in.sum()) if h_in is not None else 0), (int(e_in.sum()) if e_in is not None else 0), H


def decomposition_errors(K: np.ndarray, H: np.ndarray, a: np.ndarray, b: np.ndarray,
                         R_true: np.ndarray) -> tuple[float, float | None, int]:
    """(error of the best solution, error of the one kept by visibility or None, solutions kept)."""
    _, Rs, ts, ns = cv2.decomposeHomographyMat(H, K)
    errors = [float(rotation_angle_deg(R @ R_true.T)) for R in Rs]
    rays_a = np.c_[a, np.ones(len(a))] @ np.linalg.inv(K).T
    kept = []
    for k, (R, n) in enumerate(zip(Rs, ns)):
        n = n.ravel()
        # The face faces camera a (n . ray < 0) and camera b (R n . ray_b < 0); points in front.
        ray_b = np.r_[b.mean(axis=0), 1.0] @ np.linalg.inv(K).T
        if (rays_a @ n < 0).mean() > 0.9 and (R @ n) @ ray_b < 0:
            kept.append(k)
    chosen = min((errors[k] for k in kept), default=None) if len(kept) == 1 else None
    return min(errors), chosen, len(kept)


def diagnose_matches(scene, features, matches, depth, faces, tol: float, min_correct: int) -> dict:  # noqa: ANN001
    """Per pair: correct / symmetric matches, H vs E inliers, COLMAP's label, decompositions."""
    pycolmap = import_pycolmap()
    camera = colmap_camera(scene.K, scene.width, scene.height)
    options = pycolmap.TwoViewGeometryOptions()
    options.ransac.random_seed = 0
    symmetries = shape_symmetries(scene)
    totals = Counter()
    links, planar_cv, planar_colmap, decomp_best, decomp_kept, decomp_ambiguous = [], 0, 0, [], [], 0
    strong = 0
    for (i, j), m in matches.items():
        a, b = features[i].xy[m[:, 0]], features[j].xy[m[:, 1]]
        error = np.linalg.norm(transfer(scene, depth, i, j, a, np.eye(3)) - b, axis=1)
        correct = error < tol
        symmetric = np.zeros(len(m), bool)
        for S in symmetries:
            symmetric |= ~correct & (np.linalg.norm(transfer(scene, depth, i, j, a, S) - b, axis=1) < tol)
        totals.update(matches=len(m), correct=int(correct.sum()), symmetric=int(symmetric.sum()))
        if correct.sum() < min_correct:
            continue
        strong += 1
        links.append((i, j))
        h_in, e_in, H = pair_geometry(scene.K, a[correct], b[correct])
        planar_cv += h_in >= PLANAR_RATIO * e_in
        geometry = pycolmap.estimate_two_view_geometry(
            camera, features[i].xy + COLMAP_OFFSET, camera, features[j].xy + COLMAP_OFFSET,
            np.ascontiguousarray(m, np.uint32), options)
        kinds = pycolmap.TwoViewGeometryConfiguration
        planar_colmap += geometry.config in (kinds.PLANAR, kinds.PLANAR_OR_PANORAMIC)
        if faces[i] == faces[j] and H is not None:
            R_true = scene.gt_R[j] @ scene.gt_R[i].T  # camera i's frame → camera j's
            H_all, _ = cv2.findHomography(a, b, cv2.RANSAC, 2.0)
            best, kept, n_kept = decomposition_errors(scene.K, H_all if H_all is not None else H, a, b, R_true)
            decomp_best.append(best)
            if kept is None:
                decomp_ambiguous += 1
            else:
                decomp_kept.append(kept)
    return {"totals": totals, "links": links, "strong": strong, "planar_cv": planar_cv,
            "planar_colmap": planar_colmap, "decomp_best": decomp_best, "decomp_kept": decomp_kept,
            "decomp_ambiguous": decomp_ambiguous}


def groups(J: int, links: list[tuple[int, int]]) -> list[list[int]]:
    """Connected groups of instances (largest first), singletons included."""
    parent = list(range(J))

    def root(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for i, j in links:
        parent[root(i)] = root(j)
    out: dict[int, list[int]] = {}
    for j in range(J):
        out.setdefault(root(j), []).append(j)
    return sorted(out.values(), key=len, reverse=True)


def mirrored(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The depth-flipped rotations of poses about the object centre (the origin after the
    initialiser's recentring): R' = -(I - 2 d d^T) R, d the ray to the instance."""
    d = t / np.linalg.norm(t, axis=1, keepdims=True)
    Hs = np.eye(3)[None] - 2.0 * d[:, :, None] * d[:, None, :]
    return -Hs @ R


def diagnose_sfm(scene, faces: np.ndarray) -> dict:  # noqa: ANN001
    init = INITIALISERS.get("sfm")(scene, sfm_config(["init.planar.enabled=false"]), 0)
    how = [s["how"] for s in init.report["status"]]
    reg = np.array([not h.startswith("guess") for h in how])
    out = {"registered": int(reg.sum()), "faces_registered": dict(Counter(faces[reg].tolist())),
           "mirrored_models": init.report.get("flips", {}).get("models_mirrored")}
    if reg.sum() >= 3:
        for name, R in (("as returned", init.R), ("mirrored", mirrored(init.R, init.t))):
            e = pose_errors(R[reg], init.t[reg], scene.gt_R[reg], scene.gt_t[reg], align="sim3").rot_deg
            out[name] = {"median_deg": round(float(np.median(e)), 1),
                         "within_15": round(float(np.mean(e < 15)), 2),
                         "per_face_median": {int(f): round(float(np.median(e[faces[reg] == f])), 1)
                                             for f in np.unique(faces[reg])}}
    return out


def diagnose(folder: Path, args: argparse.Namespace) -> dict:
    scene = load_scene({"reader": "bop", "scene_dir": str(folder), "image_id": 0, "obj_id": 1})
    options = to_schema(sfm_config([]), SfmOptions, "init")
    features = extract_features(scene.image, scene.visible_masks, options.features)
    matches = match_all(features, options.matching)
    normals = face_normals(scene.mesh)
    faces = faces_shown(scene, normals)
    result = diagnose_matches(scene, features, matches, depth_image(folder), faces, args.tol, args.min_correct)
    parts = groups(scene.J, result["links"])
    cross = sum(faces[i] != faces[j] for i, j in result["links"])
    totals = result["totals"]
    report = {
        "scene": "/".join(folder.parts[-3:]), "J": scene.J, "faces_shown": dict(Counter(faces.tolist())),
        "pairs": len(matches), "matches": totals["matches"],
        "correct": round(totals["correct"] / max(totals["matches"], 1), 3),
        "symmetric_of_wrong": round(totals["symmetric"] / max(totals["matches"] - totals["correct"], 1), 3),
        "strong_pairs": result["strong"],
        "planar_H_vs_E": round(result["planar_cv"] / max(result["strong"], 1), 3),
        "planar_colmap": round(result["planar_colmap"] / max(result["strong"], 1), 3),
        "groups": [len(g) for g in parts if len(g) > 1], "isolated": sum(len(g) == 1 for g in parts),
        "group_faces": [dict(Counter(faces[g].tolist())) for g in parts if len(g) > 1],
        "cross_face_links": int(cross),
        "homography_best_median_deg": (round(float(np.median(result["decomp_best"])), 1)
                                       if result["decomp_best"] else None),
        "homography_kept_median_deg": (round(float(np.median(result["decomp_kept"])), 1)
                                       if result["decomp_kept"] else None),
        "homography_kept_within_15": (round(float(np.mean(np.array(result["decomp_kept"]) < 15)), 2)
                                      if result["decomp_kept"] else None),
        "homography_ambiguous": f"{result['decomp_ambiguous']}/{len(result['decomp_best'])}",
    }
    if not args.no_sfm:
        report["sfm"] = diagnose_sfm(scene, faces)
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenes", nargs="+", help="BOP scene folders (or folders of them)")
    parser.add_argument("--tol", type=float, default=3.0, help="px: a match is correct within this")
    parser.add_argument("--min-correct", type=int, default=10, help="correct matches that link a pair")
    parser.add_argument("--no-sfm", action="store_true", help="skip the run of init=sfm")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    reports = []
    for folder in scene_folders(args.scenes):
        reports.append(diagnose(folder, args))
        print(json.dumps(reports[-1]), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(reports, indent=1))


if __name__ == "__main__":
    main()
