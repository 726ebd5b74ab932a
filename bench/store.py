"""Episode store throughput: writer, per-frame dataset size, torch read with and without JPEG decode.

Anchor: >= 2,000 frames/s per core into torch tensors without JPEG decode, for a 200-frame
episode with camera and BEV blobs; the decode figure uses 1600x900 JPEGs.

``camera_at_model_resolution``: frames/s into tensors at 256-px width, square (256 x 256) and
aspect-kept (144 x 256), for three decodes side by side in the same run, alternating frame by
frame (median frame time, CPU time of one thread): ``full`` (full-size decode + INTER_AREA
resize), ``quarter`` (the earlier fixed 1/4 DCT-scaled decode) and ``reduced`` (the loader's
choice: the largest 1/2, 1/4 or 1/8 reduction still covering the request). Through
``FrameDataset`` on the bench JPEGs (noisy 1600x900 images, a hard case for entropy decoding),
and ``decode_camera`` alone on the real nuScenes CAM_FRONT (1600x900) and Waymo FRONT
(1920x1280) JPEGs when the real-data samples are present, also at the XYZ-Drive camera sizes
(112 and 224 px). Target: >= 300 frames/s per core at 256-px width. ``anchor_before`` /
``anchor_after``: the full decode of the real CAM_FRONT vs ``perf-anchors.md`` (load drift).
``read_frames_per_s_with_jpeg_decode`` stays at the default 224 px.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
REALDATA = Path(os.environ.get("MDNEX_REALDATA", Path(__file__).resolve().parents[2] / "shared" / "realdata"))
REAL_JPEGS = {
    "nuscenes_cam_front_1600x900": "nuscenes/samples/CAM_FRONT/"
                                   "n015-2018-07-24-11-22-45+0800__CAM_FRONT__1532402927612460.jpg",
    "waymo_front_1920x1280": "waymo/front.jpg",
}
SIZES = {"square_256x256": (256, 256), "aspect_144x256": (144, 256)}
MODEL_SIZES = {"xyz_drive_tiny_112x112": (112, 112), "xyz_drive_paper_224x224": (224, 224)}
"""The XYZ-Drive camera sizes (``mdnex.train`` decodes through ``decode_camera`` too)."""
MODES = ("full", "quarter", "reduced")
TARGET_256_FRAMES_PER_S = 300
DECODE_ANCHOR_MS = 6.4
"""Full OpenCV decode of the real CAM_FRONT JPEG (1600x900) in ``perf-anchors.md`` [ms, CPU time]."""


def _anchor() -> dict | None:
    """The anchor decode measured now (median of 15, CPU time), to compare machines and load."""
    import statistics

    path = REALDATA / REAL_JPEGS["nuscenes_cam_front_1600x900"]
    if not path.is_file():
        return None
    buf = np.frombuffer(path.read_bytes(), np.uint8)
    cv2.imdecode(buf, cv2.IMREAD_COLOR)
    ts = []
    for _ in range(15):
        t = time.process_time()
        cv2.imdecode(buf, cv2.IMREAD_COLOR)
        ts.append(time.process_time() - t)
    ms = statistics.median(ts) * 1e3
    return {"measured_ms": round(ms, 2), "reference_ms": DECODE_ANCHOR_MS,
            "machine_vs_reference": round(ms / DECODE_ANCHOR_MS, 2)}


def _quarter_decode(jpeg: bytes, height: int, width: int) -> np.ndarray:
    """The earlier loader's decode: always 1/4 DCT-scaled, then INTER_AREA to the request."""
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_REDUCED_COLOR_4)
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)


@contextlib.contextmanager
def _decode_mode(mode: str):
    """Force the loader's JPEG decode: ``full`` (no reduction), ``quarter`` (the earlier fixed 1/4
    decode) or ``reduced`` (the loader's own choice)."""
    from mdnex.io import torch_dataset as td

    saved = td.reduction_for, td.decode_image
    if mode == "full":
        td.reduction_for = lambda shape, h, w: 1
    elif mode == "quarter":
        td.decode_image = _quarter_decode
    try:
        yield
    finally:
        td.reduction_for, td.decode_image = saved


def _rates(one, n: int) -> dict:
    """frames/s of ``one(i)`` (one frame) for every mode: the modes alternate frame by frame, so
    load changes hit all alike, and the median frame time of each mode gives its rate."""
    import statistics

    times: dict = {m: [] for m in MODES}
    for i in range(n):
        for m in MODES:
            with _decode_mode(m):
                t0 = time.process_time()
                one(i)
                times[m].append(time.process_time() - t0)
    rate = {m: 1.0 / statistics.median(v) for m, v in times.items()}
    out = {f"{m}_frames_per_s": round(v, 1) for m, v in rate.items()}
    out["reduced_vs_full"] = round(rate["reduced"] / rate["full"], 2)
    out["reduced_vs_quarter"] = round(rate["reduced"] / rate["quarter"], 2)
    return out


def _model_resolution(ds, ids: list[str]) -> dict:
    """Frames/s into tensors at 256-px width: full vs quarter vs reduced decode (CPU time, one core)."""
    from mdnex.io.torch_dataset import FrameDataset, decode_camera, jpeg_shape, reduction_for

    res: dict = {"target_frames_per_s": TARGET_256_FRAMES_PER_S, "clock": "process CPU time, one thread",
                 "anchor_before": _anchor()}
    bench = {}
    for name, hw in SIZES.items():
        fd = FrameDataset(ds, inputs=("camera", "bev", "goal", "ego"), image_size=hw, episode_ids=ids)
        fd[0]
        bench[name] = _rates(lambda i, fd=fd: fd[i], 200)
    res["frame_dataset_bench_jpegs_1600x900"] = bench
    for label, rel in REAL_JPEGS.items():
        path = REALDATA / rel
        if not path.is_file():
            continue
        jpeg = path.read_bytes()
        per = {"jpeg_bytes": len(jpeg)}
        for name, hw in {**SIZES, **MODEL_SIZES}.items():
            per[name] = dict(_rates(lambda i, jpeg=jpeg, hw=hw: torch.from_numpy(decode_camera(jpeg, hw)), 60),
                             reduction=reduction_for(jpeg_shape(jpeg), *hw))
        res[f"decode_camera_{label}"] = per
    res["anchor_after"] = _anchor()
    return res


def _camera_jpegs(rng, n: int) -> list[bytes]:
    """n distinct 1600x900 JPEGs (distinct, so Parquet compression cannot deduplicate them)."""
    base = np.zeros((900, 1600, 3), np.uint8)
    base[:450] = (200, 170, 120)
    base[450:] = (80, 80, 80)
    noise = rng.integers(0, 40, (900, 1600, 3), dtype=np.uint8)
    out = []
    for i in range(n):
        img = cv2.add(base, np.roll(noise, 7 * i, axis=1))
        cv2.putText(img, str(i), (100, 300), cv2.FONT_HERSHEY_SIMPLEX, 8, (255, 255, 255), 12)
        out.append(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes())
    return out


def main() -> dict:
    from episode_factory import make_episode

    import mdnex
    from mdnex.io.torch_dataset import FrameDataset
    from mdnex.io.writer import DatasetWriter

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    rng = np.random.default_rng(0)
    n_eps, n_frames = 4, 200
    jpegs = _camera_jpegs(rng, n_frames)
    eps = []
    for i in range(n_eps):
        ep = make_episode(f"bench-{i}", n=n_frames, seed=i)
        ep.tables["camera"] = ep.tables["camera"].assign(jpeg=jpegs[i:] + jpegs[:i])
        eps.append(ep)
    out: dict = {"episodes": n_eps, "frames_per_episode": n_frames,
                 "mean_jpeg_bytes": float(np.mean([len(j) for j in jpegs]))}
    with tempfile.TemporaryDirectory() as d:
        w = DatasetWriter(Path(d) / "ds", command="bench")
        t0 = time.perf_counter()
        for i, ep in enumerate(eps):
            w.write_item(f"i{i}", [ep])
        w.finalize()
        dt = time.perf_counter() - t0
        out["writer_frames_per_s"] = n_eps * n_frames / dt
        size = sum(f.stat().st_size for f in (Path(d) / "ds").rglob("*") if f.is_file())
        out["bytes_per_frame"] = size / (n_eps * n_frames)
        out["bytes_per_frame_without_camera"] = out["bytes_per_frame"] - out["mean_jpeg_bytes"]
        ds = mdnex.open_dataset(Path(d) / "ds")
        for label, inputs in (("no_decode", ("bev", "goal", "ego")),
                              ("with_jpeg_decode", ("camera", "bev", "goal", "ego"))):
            fd = FrameDataset(ds, inputs=inputs, episode_ids=[f"bench-{i}" for i in range(n_eps)])
            n = len(fd) if label == "no_decode" else 200
            t0 = time.perf_counter()
            for i in range(n):
                fd[i]
            out[f"read_frames_per_s_{label}"] = n / (time.perf_counter() - t0)
        # the no-decode path minus the BEV unpack: goal/ego/action only
        fd = FrameDataset(ds, inputs=("goal", "ego"), episode_ids=[f"bench-{i}" for i in range(n_eps)])
        t0 = time.perf_counter()
        for i in range(len(fd)):
            fd[i]
        out["read_frames_per_s_vectors_only"] = len(fd) / (time.perf_counter() - t0)
        out["camera_at_model_resolution"] = _model_resolution(ds, [f"bench-{i}" for i in range(n_eps)])
    out["target_no_decode_frames_per_s"] = 2000
    out["cores"] = os.cpu_count()
    return out
