"""Episode store throughput: writer, per-frame dataset size, torch read with and without JPEG decode.

Anchor: >= 2,000 frames/s per core into torch tensors without JPEG decode, for a 200-frame
episode with camera and BEV blobs; the decode figure uses 1600x900 JPEGs.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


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
    rng = np.random.default_rng(0)
    n_eps, n_frames = 4, 200
    jpegs = _camera_jpegs(rng, n_frames)
    eps = []
    for i in range(n_eps):
        ep = make_episode(f"bench-{i}", n=n_frames, seed=i)
        ep.tables["camera"] = ep.tables["camera"].assign(jpeg=jpegs[i:] + jpegs[:i])
        eps.append(ep)
    out: dict = {"episodes": n_eps, "frames_per_episode": n_frames, "mean_jpeg_bytes": float(np.mean([len(j) for j in jpegs]))}
    with tempfile.TemporaryDirectory() as d:
        w = DatasetWriter(Path(d) / "ds", command="bench")
        t0 = time.perf_counter()
        for i, ep in enumerate(eps):
            w.write_item(f"i{i}", [ep])
        w.finalize(write_card=False)
        dt = time.perf_counter() - t0
        out["writer_frames_per_s"] = n_eps * n_frames / dt
        size = sum(f.stat().st_size for f in (Path(d) / "ds").rglob("*") if f.is_file())
        out["bytes_per_frame"] = size / (n_eps * n_frames)
        out["bytes_per_frame_without_camera"] = out["bytes_per_frame"] - out["mean_jpeg_bytes"]
        ds = mdnex.open_dataset(Path(d) / "ds")
        for label, inputs in (("no_decode", ("bev", "goal", "ego")), ("with_jpeg_decode", ("camera", "bev", "goal", "ego"))):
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
    out["target_no_decode_frames_per_s"] = 2000
    out["cores"] = os.cpu_count()
    return out
