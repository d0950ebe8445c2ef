"""Image, mask and label files: bit depths, channels, alpha, JPEG, unreadable files."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from moomins.datamodules.readers.images import read_image, read_label_image, read_mask
from moomins.errors import SceneError


def _rgb(h: int = 6, w: int = 5) -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.uniform(size=(h, w, 3))


def test_8_and_16_bit_colour_pngs_scale_to_unit_range_in_rgb_order(tmp_path: Path) -> None:
    rgb = _rgb()
    for bits, scale, dtype in ((8, 255, np.uint8), (16, 65535, np.uint16)):
        data = np.round(rgb * scale).astype(dtype)
        path = tmp_path / f"c{bits}.png"
        cv2.imwrite(str(path), data[:, :, ::-1])  # OpenCV writes BGR
        image = read_image(path)
        assert image.dtype == np.float32 and image.shape == (6, 5, 3)
        np.testing.assert_allclose(image, data / scale, atol=1e-6)


def test_rgba_drops_alpha_and_grey_stays_one_channel(tmp_path: Path) -> None:
    rgb = np.round(_rgb() * 255).astype(np.uint8)
    rgba = np.concatenate([rgb[:, :, ::-1], np.full((6, 5, 1), 17, np.uint8)], axis=2)
    cv2.imwrite(str(tmp_path / "a.png"), rgba)
    np.testing.assert_allclose(read_image(tmp_path / "a.png"), rgb / 255, atol=1e-6)

    grey16 = (np.arange(30).reshape(6, 5) * 2000).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "g.png"), grey16)
    image = read_image(tmp_path / "g.png")
    assert image.shape == (6, 5, 1)
    np.testing.assert_allclose(image[:, :, 0], grey16 / 65535, atol=1e-7)


def test_grey_alpha_png_stays_grey(tmp_path: Path) -> None:
    pil = pytest.importorskip("PIL.Image")
    data = np.stack([np.arange(30, dtype=np.uint8).reshape(6, 5) * 8, np.full((6, 5), 99, np.uint8)], -1)
    pil.fromarray(data, "LA").save(tmp_path / "la.png")
    image = read_image(tmp_path / "la.png")
    assert image.shape == (6, 5, 1)
    np.testing.assert_allclose(image[:, :, 0], data[:, :, 0] / 255, atol=1e-6)


def test_jpeg_colour_and_grey(tmp_path: Path) -> None:
    flat = np.zeros((16, 16, 3), np.uint8)
    flat[:] = (40, 120, 200)  # RGB; a flat colour survives JPEG almost exactly
    cv2.imwrite(str(tmp_path / "c.jpg"), flat[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
    np.testing.assert_allclose(read_image(tmp_path / "c.jpg")[4, 4], np.array([40, 120, 200]) / 255, atol=3 / 255)
    cv2.imwrite(str(tmp_path / "g.jpg"), np.full((16, 16), 77, np.uint8))
    grey = read_image(tmp_path / "g.jpg")
    assert grey.shape == (16, 16, 1) and abs(grey[3, 3, 0] - 77 / 255) < 2 / 255


@pytest.mark.parametrize("content", [b"", b"not an image at all"])
def test_unreadable_and_missing_images_name_the_file(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "broken.png"
    path.write_bytes(content)
    with pytest.raises(SceneError, match=r"cannot read image .*broken\.png"):
        read_image(path)
    with pytest.raises(SceneError, match=r"missing image .*absent\.png"):
        read_image(tmp_path / "absent.png")
    with pytest.raises(SceneError, match=r"cannot read mask .*broken\.png"):
        read_mask(path)


def test_mask_thresholds(tmp_path: Path) -> None:
    mask = np.zeros((8, 8), np.uint8)
    mask[2:5, 3:6] = 1  # a 0/1 mask
    cv2.imwrite(str(tmp_path / "m01.png"), mask)
    np.testing.assert_array_equal(read_mask(tmp_path / "m01.png"), mask > 0)
    colour = np.repeat((mask * 255)[:, :, None], 3, axis=2)
    cv2.imwrite(str(tmp_path / "mc.png"), colour)
    np.testing.assert_array_equal(read_mask(tmp_path / "mc.png"), mask > 0)
    big = np.zeros((32, 32), np.uint8)
    big[8:24, 8:24] = 255
    cv2.imwrite(str(tmp_path / "m.jpg"), big, [cv2.IMWRITE_JPEG_QUALITY, 60])
    assert (read_mask(tmp_path / "m.jpg") != (big > 0)).sum() <= 4  # JPEG noise does not leak


def test_label_images_grey_and_colour(tmp_path: Path) -> None:
    labels = np.zeros((6, 7), np.uint16)
    labels[0:2, 0:2] = 3
    labels[3:5, 4:7] = 12
    cv2.imwrite(str(tmp_path / "l.png"), labels)
    ids, masks = read_label_image(tmp_path / "l.png")
    assert ids.tolist() == [3, 12] and masks.shape == (2, 6, 7)
    np.testing.assert_array_equal(masks[1], labels == 12)

    colour = np.zeros((6, 7, 3), np.uint8)
    colour[labels == 3] = (255, 0, 0)
    colour[labels == 12] = (0, 0, 255)
    cv2.imwrite(str(tmp_path / "c.png"), colour)
    ids, masks = read_label_image(tmp_path / "c.png")
    assert len(ids) == 2 and masks.sum() == (labels > 0).sum()
    assert {frozenset(map(tuple, np.argwhere(m))) for m in masks} == {
        frozenset(map(tuple, np.argwhere(labels == v))) for v in (3, 12)}
