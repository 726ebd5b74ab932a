"""XYZ-Drive figures: parameter counts (paper config, meta device), CPU latency per query step
(tiny, batch 1 and 16), training steps/s (tiny, batch 16).

``python -m bench model --config paper`` instead builds the paper config (random weights) in
bf16 on a CUDA device and times one forward pass per query at batch 1 and 16 against the
paper's 100 ms control window; without a CUDA device it says so and reports no figure.

Anchor, same run: the ``pure-pursuit`` baseline's ``act`` latency on the same observations.
Reported anchor (model-facts.md section 4, not re-run): a timm-based tiny stack of the same
shape trained at 1.41-1.57 s per step at batch 8 on this kind of 2-core CPU. No GPU is used.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import pandas as pd
import torch

REPEATS = 5


def _observations(b: int, rng: np.random.Generator):
    import cv2

    from mdnex.sim.observation import Observations

    img = rng.integers(0, 255, (450, 800, 3), dtype=np.uint8)
    jpeg = cv2.imencode(".jpg", img)[1].tobytes()
    bev = (rng.random((b, 13, 256, 256)) > 0.8).astype(np.uint8)
    bev[:, 0] = 1
    goal = np.c_[rng.uniform(5, 15, b), rng.uniform(-3, 3, b), rng.normal(0, 5, (b, 2)), rng.normal(0, 0.2, b)]
    ego = np.c_[rng.uniform(2, 10, b), np.zeros(b), np.zeros(b), np.zeros(b)]
    return Observations(episode_ids=tuple(f"ep-{i:04d}" for i in range(b)), frame_index=np.zeros(b, np.int32),
                        pose=np.zeros((b, 3)), camera_jpeg=(jpeg,) * b, bev=bev, goal=goal.astype(np.float32),
                        ego=ego.astype(np.float32))


def _infos(b: int):
    from mdnex.format.records import VehicleSpec
    from mdnex.metrics.rules import load_rules
    from mdnex.plugin import EpisodeInfo

    route = pd.DataFrame({"waypoint_index": np.arange(5, dtype=np.int32), "station_m": np.arange(5) * 10.0,
                          "x_m": np.arange(5) * 10.0, "y_m": np.zeros(5), "yaw_rad": np.zeros(5),
                          "is_goal": [False] * 4 + [True]})
    return [EpisodeInfo(f"ep-{i:04d}", VehicleSpec(), route, load_rules(), time_limit_s=20.0,
                        goal_pose=(40.0, 0.0, 0.0))
            for i in range(b)]


def _time(fn) -> float:
    fn()  # warm-up
    t = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return float(np.median(t))


def _train_rate(steps: int = 6) -> float:
    from mdnex.format.bev import pack_layers
    from mdnex.metrics.rules import load_rules
    from mdnex.models.xyz_drive import build_model, tiny
    from mdnex.train.data import SampleSet, SampleSpec
    from mdnex.train.loop import TrainOptions, _pick, compute_losses

    rng = np.random.default_rng(0)
    n = 64
    words = np.stack([pack_layers((rng.random((13, 256, 256)) > 0.8).astype(np.uint8)) for _ in range(4)])
    a = {"action": np.c_[rng.normal(0, 0.05, n), rng.uniform(0, 0.4, n)].astype(np.float32),
         "goal": rng.normal(0, 5, (n, 5)).astype(np.float32), "ego": rng.random((n, 4)).astype(np.float32),
         "camera": rng.integers(0, 255, (n, 3, 112, 112), dtype=np.uint8), "bev_words": words[np.arange(n) % 4],
         "obstacles": np.zeros((n, 20, 18, 3), np.float32),
         "vehicle": np.tile(np.array([[4.084, 1.73, 1.35, 2.588]], np.float32), (n, 1)),
         "next": np.r_[np.arange(1, n), -1], "frame_index": np.arange(n, dtype=np.int32),
         "episode": np.zeros(n, np.int32)}
    a["obstacles"][..., :2] = 1e3
    samples = SampleSet(a, ["the car keeps following the lane"] * n, np.zeros(n, bool), ["ep"], SampleSpec(112))
    model = build_model(tiny())
    opt = TrainOptions(batch_size=16)
    params = [p for p in model.parameters() if p.requires_grad]
    optim = torch.optim.AdamW(params, lr=1e-3)
    rules = load_rules().rollout

    def one(step):
        r = np.random.default_rng(step)
        idx, na, has = _pick(samples, r, 16)
        loss, _ = compute_losses(model, samples, idx, na, has, rules, r, opt)
        optim.zero_grad()
        loss.backward()
        optim.step()

    one(0)
    t0 = time.perf_counter()
    for s in range(1, steps + 1):
        one(s)
    return steps / (time.perf_counter() - t0)


PAPER_WINDOW_S = 0.1
"""The paper's control period: a 10 Hz query has 100 ms for its forward pass."""


def forward_latency(config: str, device: str, dtype: torch.dtype, batches=(1, 16)) -> dict:
    """Median forward time [s] per call of the ``config`` model (random weights) on ``device``."""
    from mdnex.models.xyz_drive import build_model, get_config

    cfg = get_config(config)
    with torch.device(device):
        model = build_model(cfg).to(dtype=dtype).eval()
    px = cfg.vision.image_px
    out = {}
    for b in batches:
        g = torch.Generator(device=device).manual_seed(0)
        batch = {"camera": torch.rand(b, 3, px, px, generator=g, device=device, dtype=dtype),
                 "bev": (torch.rand(b, len(cfg.bev_layers), cfg.map_px, cfg.map_px, generator=g, device=device)
                         > 0.8).to(dtype),
                 "goal": torch.randn(b, 5, generator=g, device=device, dtype=dtype),
                 "ego": torch.rand(b, 4, generator=g, device=device, dtype=dtype)}

        def call():
            with torch.no_grad():
                model(batch)
            if device.startswith("cuda"):
                torch.cuda.synchronize()

        out[f"batch_{b}"] = round(_time(call), 5)
    return out


def paper_on_gpu() -> dict:
    """The paper config in bf16 on the CUDA device, or a note that one is needed."""
    if not torch.cuda.is_available():
        print("bench model --config paper needs a CUDA GPU (the paper config is 10.7 B parameters in bf16); "
              "none here, so no figure", file=sys.stderr)
        return {"config": "paper", "device": "none", "figure": None,
                "note": "needs a CUDA GPU; no figure on a CPU-only machine"}
    lat = forward_latency("paper", "cuda", torch.bfloat16)
    return {"config": "paper", "device": torch.cuda.get_device_name(0), "dtype": "bfloat16",
            "forward_s_per_call": lat, "paper_window_s": PAPER_WINDOW_S,
            "within_window": {k: v <= PAPER_WINDOW_S for k, v in lat.items()}}


def main(argv: list[str] | None = None) -> dict:
    import argparse

    parser = argparse.ArgumentParser(prog="python -m bench model")
    parser.add_argument("--config", choices=("tiny", "paper"), default="tiny",
                        help="tiny: CPU figures (default); paper: bf16 forward latency on a CUDA GPU")
    if parser.parse_args(argv or []).config == "paper":
        return paper_on_gpu()
    return tiny_figures()


def tiny_figures() -> dict:
    from mdnex.models.baselines.pure_pursuit import PurePursuitModel
    from mdnex.models.xyz_drive import DEFAULT_CHECKPOINT, info
    from mdnex.models.xyz_drive.plugin import XYZDrivePlugin

    torch.set_num_threads(1)  # the plugin's default; see docs/model.md
    t0 = time.perf_counter()
    paper = info("paper")
    meta_build_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    out = {"torch_threads": torch.get_num_threads(), "gpu": "none (CPU only)",
           "paper_params": {"total": paper["total"], "trainable": paper["trainable"],
                            "backbone_total": paper["backbone"]["total"],
                            "backbone_trainable": paper["backbone"]["trainable"],
                            "parts": {k: v["total"] for k, v in paper["parts"].items()},
                            "meta_build_s": round(meta_build_s, 2)},
           "tiny_params": {k: v for k, v in info("tiny").items() if k in ("total", "trainable")},
           "latency_s_per_step": {}}
    pp = PurePursuitModel()
    for b in (1, 16):
        obs = _observations(b, rng)
        row = {}
        for label, kw in (("full", {}), ("no_explanation", {"explain": False}),
                          ("no_explanation_no_monitor", {"explain": False, "monitor": False})):
            plug = XYZDrivePlugin(checkpoint=str(DEFAULT_CHECKPOINT), **kw)
            plug.reset(_infos(b))
            with torch.no_grad():
                row[label] = _time(lambda: plug.act(obs))
        pp.reset(_infos(b))
        row["anchor_pure_pursuit"] = _time(lambda: pp.act(obs))
        row["ratio_full_vs_pure_pursuit"] = row["full"] / row["anchor_pure_pursuit"]
        out["latency_s_per_step"][f"batch_{b}"] = {k: round(v, 5) for k, v in row.items()}
    rate = _train_rate()
    out["train_steps_per_s_batch16"] = round(rate, 3)
    out["train_s_per_step_batch16"] = round(1 / rate, 3)
    out["reported_anchor_train_s_per_step_batch8"] = [1.41, 1.57]
    return out
