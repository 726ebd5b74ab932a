"""Camera JPEGs decode at a DCT-reduced size when less than full resolution is asked for."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mdnex.io import torch_dataset as td
from mdnex.io.torch_dataset import decode_camera, decode_image, jpeg_shape, reduction_for

MAX_MEAN_ABS_DIFF = 3.0
"""Bound on the mean |reduced - (full decode + resize)| [0-255 levels]. Measured on the real
nuScenes CAM_FRONT: 1.21 at 224 px (1/4), 2.64 at 112 px (1/8), 0.32 at 256 px (1/2), 0.85 at
144 x 256 (1/4); on the Waymo FRONT at most 1.64; on this file's scenes at most 1.63 (112 px, 1/8)."""


def _scene(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A road-camera-like BGR image: sky and road gradients, lane lines, boxes, text, sensor noise."""
    rng = np.random.default_rng(seed)
    y = np.linspace(0, 1, h)[:, None, None]
    x = np.linspace(0, 1, w)[None, :, None]
    sky = np.array([230, 190, 140]) * (1 - 0.4 * y) + 10 * x
    road = np.array([90, 90, 95]) * (0.6 + 0.6 * y) + 0 * x
    img = np.where(y < 0.5, sky, road).astype(np.float32)
    img += rng.normal(0, 4, (h, w, 3))
    img = np.clip(img, 0, 255).astype(np.uint8)
    for k in range(-3, 4):
        cv2.line(img, (w // 2 + k * w // 12, h), (w // 2 + k * w // 80, h // 2), (240, 240, 240), max(2, w // 300))
    for _ in range(6):
        x0, y0 = int(rng.integers(0, w - w // 8)), int(rng.integers(h // 2, h - h // 6))
        cv2.rectangle(img, (x0, y0), (x0 + w // 10, y0 + h // 8), tuple(int(c) for c in rng.integers(0, 255, 3)), -1)
    cv2.putText(img, "MDNEX 0042", (w // 20, h // 5), cv2.FONT_HERSHEY_SIMPLEX, w / 600, (20, 20, 200),
                max(2, w // 400))
    return img


def _jpeg(img: np.ndarray, quality: int = 85) -> bytes:
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()


def _full_then_resize(jpeg: bytes, h: int, w: int) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


@pytest.fixture(scope="module")
def nus_jpeg() -> bytes:
    return _jpeg(_scene(900, 1600))


@pytest.fixture(scope="module")
def waymo_jpeg() -> bytes:
    return _jpeg(_scene(1280, 1920, seed=1))


def test_jpeg_shape_reads_the_frame_header(nus_jpeg, waymo_jpeg):
    assert jpeg_shape(nus_jpeg) == (900, 1600)
    assert jpeg_shape(waymo_jpeg) == (1280, 1920)
    progressive = cv2.imencode(".jpg", _scene(90, 160), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    assert jpeg_shape(progressive) == (90, 160)
    png = cv2.imencode(".png", _scene(20, 30))[1].tobytes()
    assert jpeg_shape(png) is None and jpeg_shape(b"") is None and jpeg_shape(nus_jpeg[:20]) is None


def test_reduction_is_the_largest_that_covers_the_request():
    nus, wm = (900, 1600), (1280, 1920)
    assert reduction_for(nus, 112, 112) == 8      # 113 x 200
    assert reduction_for(nus, 224, 224) == 4      # 225 x 400
    assert reduction_for(nus, 226, 226) == 2      # 450 x 800
    assert reduction_for(nus, 256, 256) == 2
    assert reduction_for(nus, 144, 256) == 4
    assert reduction_for(nus, 451, 800) == 1
    assert reduction_for(nus, 900, 1600) == 1
    assert reduction_for(wm, 224, 224) == 4       # 320 x 480; 1/8 gives 160 rows
    assert reduction_for(wm, 160, 240) == 8
    assert reduction_for(None, 10, 10) == 1


@pytest.mark.parametrize("hw", [(112, 112), (224, 224), (256, 256), (144, 256), (28, 28), (64, 100)])
def test_reduced_decode_is_close_to_full_decode_and_resize(nus_jpeg, waymo_jpeg, hw):
    for jpeg in (nus_jpeg, waymo_jpeg):
        got = decode_image(jpeg, *hw)
        want = _full_then_resize(jpeg, *hw)
        assert got.shape == want.shape == (*hw, 3) and got.dtype == np.uint8
        assert reduction_for(jpeg_shape(jpeg), *hw) > 1
        diff = np.abs(got.astype(np.int16) - want.astype(np.int16))
        assert diff.mean() < MAX_MEAN_ABS_DIFF, (hw, diff.mean())


def test_real_camera_jpegs_close(realdata):
    paths = [realdata / "nuscenes" / "samples" / "CAM_FRONT" /
             "n015-2018-07-24-11-22-45+0800__CAM_FRONT__1532402927612460.jpg", realdata / "waymo" / "front.jpg"]
    for p in paths:
        jpeg = p.read_bytes()
        for hw in ((112, 112), (224, 224), (256, 256), (144, 256)):
            diff = np.abs(decode_image(jpeg, *hw).astype(np.int16) - _full_then_resize(jpeg, *hw).astype(np.int16))
            assert diff.mean() < MAX_MEAN_ABS_DIFF, (p.name, hw, diff.mean())


def test_full_resolution_request_is_byte_identical(nus_jpeg):
    img = cv2.imdecode(np.frombuffer(nus_jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert np.array_equal(decode_image(nus_jpeg, 900, 1600), img)
    assert np.array_equal(decode_image(nus_jpeg, 600, 1200), _full_then_resize(nus_jpeg, 600, 1200))
    want = img[:, :, ::-1].transpose(2, 0, 1).astype(np.float32) / 255.0
    got = decode_camera(nus_jpeg, (900, 1600))
    assert got.dtype == np.float32 and np.array_equal(got, want)


def test_decode_camera_layout_and_square_size(nus_jpeg):
    img = decode_image(nus_jpeg, 224, 224)
    got = decode_camera(nus_jpeg, 224)
    assert got.shape == (3, 224, 224) and got.dtype == np.float32 and got.flags.c_contiguous
    assert np.array_equal(got, np.ascontiguousarray(img[:, :, ::-1].transpose(2, 0, 1), dtype=np.float32) / 255.0)
    assert decode_camera(nus_jpeg, (144, 256)).shape == (3, 144, 256)


def test_quarter_size_request_matches_the_fixed_quarter_decode(nus_jpeg):
    """224 px on a 1600x900 JPEG decodes at 1/4 as before: the same bytes as the earlier loader."""
    img = cv2.imdecode(np.frombuffer(nus_jpeg, np.uint8), cv2.IMREAD_REDUCED_COLOR_4)
    img = cv2.resize(img, (224, 224), interpolation=cv2.INTER_AREA)
    want = np.ascontiguousarray(img[:, :, ::-1].transpose(2, 0, 1), dtype=np.float32) / 255.0
    assert np.array_equal(decode_camera(nus_jpeg, 224), want)


def test_undecodable_bytes_raise_cv2_error(nus_jpeg):
    with pytest.raises(cv2.error):
        decode_camera(b"not a jpeg", 64)
    with pytest.raises(cv2.error):
        decode_camera(nus_jpeg[:2] + bytes(100), 64)


def test_frame_dataset_rectangular_image_size(tmp_path, nus_jpeg):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from episode_factory import make_episode

    import mdnex
    from mdnex.io.writer import DatasetWriter

    ep = make_episode("ep-cam", n=30, seed=0)
    ep.tables["camera"] = ep.tables["camera"].assign(jpeg=[nus_jpeg] * len(ep.tables["camera"]))
    w = DatasetWriter(tmp_path / "ds", command="test")
    w.write_item("i0", [ep])
    w.finalize()
    ds = mdnex.open_dataset(tmp_path / "ds")
    fd = td.FrameDataset(ds, inputs=("camera",), image_size=(144, 256), episode_ids=["ep-cam"])
    s = fd[0]
    assert s["camera"].shape == (3, 144, 256) and bool(s["has_image"])
    assert np.array_equal(s["camera"].numpy(), decode_camera(nus_jpeg, (144, 256)))
    sq = td.FrameDataset(ds, inputs=("camera",), image_size=64, episode_ids=["ep-cam"])[0]
    assert sq["camera"].shape == (3, 64, 64)


def test_exif_rotated_jpeg_still_covers_the_request(nus_jpeg):
    """An EXIF orientation of 90 degrees swaps the decoded sides; a reduction chosen from the frame
    header that no longer covers the request falls back to the full decode."""
    import struct

    tiff = b"II*\x00" + struct.pack("<IH", 8, 1) + struct.pack("<HHII", 0x0112, 3, 1, 6) + struct.pack("<I", 0)
    app1 = b"Exif\x00\x00" + tiff
    rotated = nus_jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + nus_jpeg[2:]
    assert jpeg_shape(rotated) == (900, 1600)
    full = cv2.imdecode(np.frombuffer(rotated, np.uint8), cv2.IMREAD_COLOR)
    if full.shape[:2] != (1600, 900):
        pytest.skip("this OpenCV build does not apply EXIF orientation")
    assert np.array_equal(decode_image(rotated, 120, 300), _full_then_resize(rotated, 120, 300))
    got = decode_image(rotated, 224, 224)
    diff = np.abs(got.astype(np.int16) - _full_then_resize(rotated, 224, 224).astype(np.int16))
    assert got.shape == (224, 224, 3) and diff.mean() < MAX_MEAN_ABS_DIFF
