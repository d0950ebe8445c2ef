"""segmenter=files: PNG folders, label images and COCO JSON (RLE, compressed RLE, polygons)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from moomins.errors import SceneError
from moomins.init.segmentation import segment
from moomins.init.segmentation.files import decode_rle, decode_rle_counts, read_mask_source
from moomins.scene import MultiInstanceScene

H, W = 24, 32


def _masks() -> np.ndarray:
    masks = np.zeros((3, H, W), bool)
    masks[0, 2:8, 3:10] = True
    masks[1, 10:20, 12:15] = True
    masks[2, 5:9, 20:30] = True
    masks[2, 15, 25] = True
    return masks


def _runs(mask: np.ndarray) -> list[int]:
    flat = mask.T.reshape(-1)  # column-major
    runs, value, count = [], False, 0
    for pixel in flat:
        if pixel != value:
            runs.append(count)
            value, count = pixel, 0
        count += 1
    runs.append(count)
    return runs


def _compress(runs: list[int]) -> str:
    """COCO's string form, written from the format's definition (the inverse of the decoder)."""
    out = []
    for i, run in enumerate(runs):
        x = run - runs[i - 2] if i > 2 else run
        more = True
        while more:
            c = x & 0x1F
            x >>= 5
            more = (x != -1) if (c & 0x10) else (x != 0)
            if more:
                c |= 0x20
            out.append(chr(c + 48))
    return "".join(out)


def _scene() -> MultiInstanceScene:
    return MultiInstanceScene(image=np.zeros((H, W, 3), np.float32), K=np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]]),
                              visible_masks=np.zeros((0, H, W), bool), has_masks=False)


def test_rle_counts_and_compressed_strings_decode_to_the_masks() -> None:
    for mask in _masks():
        runs = _runs(mask)
        assert decode_rle_counts(_compress(runs)) == runs
        assert np.array_equal(decode_rle({"size": [H, W], "counts": runs}, H, W, "test"), mask)
        assert np.array_equal(decode_rle({"size": [H, W], "counts": _compress(runs)}, H, W, "test"), mask)


def test_rle_of_another_size_is_rejected() -> None:
    with pytest.raises(SceneError, match="size"):
        decode_rle({"size": [W, H], "counts": [H * W]}, H, W, "masks.json")


def test_coco_json_png_folder_and_label_image_give_the_same_masks(tmp_path) -> None:
    masks = _masks()
    annotations = [{"id": 10 + k, "image_id": 0, "segmentation": {"size": [H, W], "counts": _compress(_runs(m))}}
                   for k, m in enumerate(masks)]
    annotations.append({"id": 99, "image_id": 1, "segmentation": {"size": [H, W], "counts": [H * W]}})
    (tmp_path / "masks.json").write_text(json.dumps({"annotations": annotations}))
    coco, ids, _ = read_mask_source(tmp_path / "masks.json", H, W, image_id=0)
    assert np.array_equal(coco, masks) and ids.tolist() == [10, 11, 12]

    folder = tmp_path / "png"
    folder.mkdir()
    for k, m in enumerate(masks):
        cv2.imwrite(str(folder / f"{k:03d}.png"), m.astype(np.uint8) * 255)
    png, ids, names = read_mask_source(folder, H, W)
    assert np.array_equal(png, masks) and ids.tolist() == [0, 1, 2] and names[0] == "000.png"

    labels = np.zeros((H, W), np.uint8)
    for k, m in enumerate(masks):
        labels[m] = 5 + k
    cv2.imwrite(str(tmp_path / "labels.png"), labels)
    lab, ids, _ = read_mask_source(tmp_path / "labels.png", H, W)
    assert np.array_equal(lab, masks) and ids.tolist() == [5, 6, 7]

    scene, report = segment(_scene(), {"name": "files", "path": str(tmp_path / "labels.png")})
    assert scene.J == 3 and scene.instance_ids.tolist() == [5, 6, 7] and report["instances"] == 3


def test_coco_polygons_fill_the_pixel_centres_inside() -> None:
    from moomins.init.segmentation.files import _polygons

    square = _polygons([[2.0, 2.0, 8.0, 2.0, 8.0, 6.0, 2.0, 6.0]], H, W, "test")
    # Continuous corners (2, 2)-(8, 6): pixel centres x+0.5 in [2, 8] → columns 2..7, rows 2..5.
    assert square[2:6, 2:8].all() and square.sum() == 24


def test_missing_path_and_wrong_sizes_raise_clear_errors(tmp_path) -> None:
    with pytest.raises(SceneError, match="does not exist"):
        read_mask_source(tmp_path / "nothing", H, W)
    cv2.imwrite(str(tmp_path / "labels.png"), np.ones((H + 1, W), np.uint8))
    with pytest.raises(SceneError, match="image is"):
        read_mask_source(tmp_path / "labels.png", H, W)
