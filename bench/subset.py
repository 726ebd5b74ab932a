"""Subset selection on a synthesised 10,000-episode episodes table.

Target: < 1 s for reading ``episodes.parquet`` plus evaluating a ``--where`` expression.
Side by side in one run: the vectorised evaluator against (a) the same condition written as a
hand-made pandas mask (lower bound) and (b) a per-row Python evaluation (what a naive
interpreter would do). Also times the seeded split and the overlap check at this size.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

N_EPISODES = 10_000
WHERE = "has_camera and route_length > 30 and 'rain' in tags and source in ['nuscenes', 'waymo']"


def synth_episodes(n: int = N_EPISODES, seed: int = 0) -> pd.DataFrame:
    """An episodes table with the real schema and plausible value ranges."""
    from mdnex.format import schema as S

    rng = np.random.default_rng(seed)
    src = rng.choice(["nuscenes", "waymo", "bddx"], n, p=[0.45, 0.45, 0.10])
    logs = rng.integers(0, n // 8, n)
    loc = np.where(src == "nuscenes", rng.choice(["boston-seaport", "singapore-onenorth"], n),
                   np.where(src == "waymo", rng.choice(["location_sf", "location_phx"], n), "berkeley"))
    x0, y0 = rng.uniform(0, 3000, n), rng.uniform(0, 3000, n)
    span = rng.uniform(5, 120, (n, 2))
    tag_pool = np.array(["rain", "night", "intersection", "highway", "parking"])
    tags = [list(tag_pool[rng.random(5) < 0.2]) for _ in range(n)]
    df = pd.DataFrame({
        "episode_id": [f"ep-{i:06d}" for i in range(n)], "source": src, "source_dataset": src,
        "source_id": [f"{s}-log{l}" for s, l in zip(src, logs)], "log_id": [f"{s}-log{l}" for s, l in zip(src, logs)],
        "split": "unassigned", "location": loc, "start_timestamp_us": np.arange(n, dtype=np.int64) * 10**7,
        "dt_s": 0.1, "n_frames": np.full(n, 200, np.int32), "window_start_frame": np.zeros(n, np.int32),
        "duration_s": 19.9, "route_length_m": rng.uniform(0, 200, n), "mean_speed_mps": rng.uniform(0, 15, n),
        "max_speed_mps": rng.uniform(5, 25, n), "mean_abs_curvature_1pm": rng.exponential(0.01, n),
        "max_abs_curvature_1pm": rng.exponential(0.05, n), "heading_change_rad": rng.normal(0, 1, n),
        "tags": tags, "has_camera": rng.random(n) < 0.9, "has_can": src == "nuscenes",
        "has_traffic_lights": rng.random(n) < 0.5, "has_explanations": src == "bddx",
        "global_min_x_m": x0, "global_min_y_m": y0, "global_max_x_m": x0 + span[:, 0],
        "global_max_y_m": y0 + span[:, 1], "fingerprint": [f"{i:064x}" for i in range(n)],
    })
    return S.conform(pa.Table.from_pandas(df, preserve_index=False), S.EPISODES, "bench")


def _link_subset_10k(table: pa.Table) -> tuple[float, float]:
    """Seconds for ``make_subset --link`` of the WHERE matches of a 10k-episode dataset, and for its card.

    Episode folders hold only ``meta.json`` (the link mode reads nothing else), so the card's
    per-episode scan finds no tables and only the table-level sections cost time.
    """
    import json

    from mdnex.io.manifest import build_manifest, write_episodes_table
    from mdnex.subset.build import make_subset
    from mdnex.subset.card import write_data_card
    from mdnex.subset.select import Selection

    rows = table.to_pylist()
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "src"
        metas = []
        for r in rows:
            d = src / "episodes" / r["episode_id"]
            d.mkdir(parents=True)
            meta = {"row": r, "stats": {"n_agent_tracks": 10, "map_layers": {"lane_centerline": 20}}}
            (d / "meta.json").write_text(json.dumps(meta, default=str))
            metas.append(meta)
        write_episodes_table(src, rows)
        (src / "mdnex.json").write_text(json.dumps(build_manifest(metas, "bench")))
        t = time.perf_counter()
        make_subset([src], Path(tmp) / "out", Selection(where=WHERE), mode="link")
        t_link = time.perf_counter() - t
        t = time.perf_counter()
        write_data_card(Path(tmp) / "out")
        t_card = time.perf_counter() - t
    return t_link, t_card


def _best(fn, repeat: int = 5) -> float:
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main() -> dict:
    from mdnex.subset.expr import evaluate
    from mdnex.subset.overlap import check_overlap
    from mdnex.subset.presets import MDNEX_OUTDOOR_COUNTS
    from mdnex.subset.select import Selection, select
    from mdnex.subset.split import SplitSpec, assign_splits

    table = synth_episodes()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "episodes.parquet"
        pq.write_table(table, path, compression="zstd")
        t_load = _best(lambda: pq.read_table(path).to_pandas())
        df = pq.read_table(path).to_pandas()

    mask = evaluate(WHERE, df)
    t_where = _best(lambda: evaluate(WHERE, df))

    def by_hand():
        return (df["has_camera"].to_numpy() & (df["route_length_m"].to_numpy() > 30)
                & df["tags"].map(lambda t: "rain" in t).to_numpy()
                & df["source"].isin(["nuscenes", "waymo"]).to_numpy())

    assert np.array_equal(by_hand(), mask)
    t_hand = _best(by_hand)

    def per_row():
        return np.array([bool(r["has_camera"]) and r["route_length_m"] > 30 and "rain" in list(r["tags"])
                         and r["source"] in ("nuscenes", "waymo") for _, r in df.iterrows()])

    assert np.array_equal(per_row(), mask)
    t_row = _best(per_row, repeat=1)

    sel = Selection(where=WHERE, fraction=0.5, seed=1)
    t_select = _best(lambda: select(df, sel))
    spec = SplitSpec(MDNEX_OUTDOOR_COUNTS, seed=0, min_test_episodes=50)
    t_split = _best(lambda: assign_splits(df, spec), repeat=3)
    half = len(df) // 2
    a, b = df.iloc[:half], df.iloc[half:]
    rep = check_overlap(a, b)
    t_overlap = _best(lambda: check_overlap(a, b), repeat=2)
    t_link, t_card = _link_subset_10k(table)
    return {
        "episodes": len(df), "where": WHERE, "matches": int(mask.sum()),
        "make_subset_link_10k_s": round(t_link, 3),
        "data_card_alone_s": round(t_card, 3),
        "load_episodes_parquet_s": round(t_load, 4),
        "where_eval_s": round(t_where, 4),
        "load_plus_where_s": round(t_load + t_where, 4),
        "target_s": 1.0,
        "hand_pandas_mask_s": round(t_hand, 4),
        "per_row_python_s": round(t_row, 4),
        "ratio_where_vs_hand_mask": round(t_where / t_hand, 2),
        "speedup_where_vs_per_row": round(t_row / t_where, 1),
        "select_with_fraction_s": round(t_select, 4),
        "split_by_log_10k_s": round(t_split, 4),
        "overlap_5k_vs_5k_s": round(t_overlap, 4),
        "overlap_findings": {"logs": len(rep["shared_logs"]), "ground_pairs": len(rep["shared_ground"])},
    }
