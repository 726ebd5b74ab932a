"""Leakage checks between two episodes tables: shared logs, shared content, shared ground.

* log: the same ``(source, log_id)`` appears on both sides;
* fingerprint: byte-identical episode content on both sides;
* geography: same ``location`` and intersecting global extents (``global_min_x_m`` ...),
  optionally refined to ego paths within a buffer distance, only for sources whose global
  frame is a shared map frame (nuScenes: one frame per location). Waymo poses live in a
  per-segment frame, so boxes from two segments are not
  comparable and are skipped (and the report says so).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pandas as pd

GEO_SOURCES_DEFAULT = ("nuscenes",)
"""Sources whose global coordinates share one frame per location."""

_EXTENT = ["global_min_x_m", "global_min_y_m", "global_max_x_m", "global_max_y_m"]
_CHUNK = 2048


@dataclass(frozen=True)
class OverlapOptions:
    """Which checks to run; ``min_overlap_m2`` is the area two boxes must share [m^2]."""

    checks: tuple[str, ...] = ("log", "fingerprint", "geography")
    geo_sources: tuple[str, ...] = GEO_SOURCES_DEFAULT
    min_overlap_m2: float = 0.0
    max_listed: int = 50
    path_buffer_m: float | None = None
    """When set (and path loaders are given), a box pair counts only if the two ego paths come
    within this distance [m] of each other (the boxes of two L-shaped drives can intersect
    while the roads they drove are a block apart)."""

    def __post_init__(self) -> None:
        if self.path_buffer_m is not None and not (np.isfinite(self.path_buffer_m) and self.path_buffer_m >= 0):
            raise ValueError("path_buffer_m must be >= 0")
        bad = set(self.checks) - {"log", "fingerprint", "geography"}
        if bad:
            raise ValueError(f"unknown overlap check {sorted(bad)[0]!r}")
        if not (np.isfinite(self.min_overlap_m2) and self.min_overlap_m2 >= 0):
            raise ValueError("min_overlap_m2 must be >= 0")


def _shared_logs(a: pd.DataFrame, b: pd.DataFrame) -> list[dict]:
    ka = a.groupby(["source", "log_id"])["episode_id"].apply(list)
    kb = b.groupby(["source", "log_id"])["episode_id"].apply(list)
    common = ka.index.intersection(kb.index)
    return [{"source": s, "log_id": l, "episodes_a": ka[(s, l)], "episodes_b": kb[(s, l)]}
            for s, l in sorted(common)]


def _shared_fingerprints(a: pd.DataFrame, b: pd.DataFrame) -> list[dict]:
    fa = a.dropna(subset=["fingerprint"]).groupby("fingerprint")["episode_id"].apply(list)
    fb = b.dropna(subset=["fingerprint"]).groupby("fingerprint")["episode_id"].apply(list)
    common = fa.index.intersection(fb.index)
    return [{"fingerprint": f, "episodes_a": fa[f], "episodes_b": fb[f]} for f in sorted(common)]


def _box_pairs(ea: np.ndarray, eb: np.ndarray, min_area: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Index pairs (i, j) and shared areas [m^2] of intersecting boxes ea[i], eb[j] (rows: minx miny maxx maxy)."""
    ii, jj, aa = [], [], []
    for s in range(0, len(ea), _CHUNK):
        A = ea[s:s + _CHUNK, None, :]
        w = np.minimum(A[..., 2], eb[None, :, 2]) - np.maximum(A[..., 0], eb[None, :, 0])
        h = np.minimum(A[..., 3], eb[None, :, 3]) - np.maximum(A[..., 1], eb[None, :, 1])
        # a straight path has a zero-width box: touching counts, so compare with >= 0
        hit = (w >= 0) & (h >= 0)
        area = np.clip(w, 0, None) * np.clip(h, 0, None)
        if min_area > 0:
            hit &= area >= min_area
        i, j = np.nonzero(hit)
        ii.append(i + s)
        jj.append(j)
        aa.append(area[i, j])
    if not ii:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0)
    return np.concatenate(ii), np.concatenate(jj), np.concatenate(aa)


PathLoader = Callable[[str], np.ndarray]
"""episode_id -> (N, 2) global ego path [m] (source frame)."""


def _refine_by_path(pairs: list[dict], opts: OverlapOptions, paths_a: PathLoader, paths_b: PathLoader) -> list[dict]:
    """Keep the box pairs whose ego paths come within ``opts.path_buffer_m``; adds ``path_distance_m``."""
    import shapely

    if not pairs:
        return pairs
    cache: dict[tuple[str, str], object] = {}

    def line(side: str, eid: str):
        key = (side, eid)
        if key not in cache:
            xy = np.asarray((paths_a if side == "a" else paths_b)(eid), float).reshape(-1, 2)
            xy = xy[np.isfinite(xy).all(axis=1)]
            cache[key] = shapely.linestrings(xy) if len(xy) >= 2 else (shapely.points(xy[0]) if len(xy) else None)
        return cache[key]

    ga = np.array([line("a", p["episode_a"]) for p in pairs], dtype=object)
    gb = np.array([line("b", p["episode_b"]) for p in pairs], dtype=object)
    dist = shapely.distance(ga, gb)   # NaN where a path is missing: such a pair is kept (cannot rule it out)
    out = []
    for p, d in zip(pairs, dist):
        if not np.isfinite(d) or d <= opts.path_buffer_m:
            out.append({**p, "path_distance_m": None if not np.isfinite(d) else round(float(d), 2)})
    return out


def _shared_ground(a: pd.DataFrame, b: pd.DataFrame, opts: OverlapOptions) -> tuple[list[dict], dict]:
    pairs: list[dict] = []
    info = {"compared_sources": list(opts.geo_sources), "skipped_episodes": {}}
    for side, df in (("a", a), ("b", b)):
        skipped = df[~df["source"].isin(opts.geo_sources)]
        if len(skipped):
            info["skipped_episodes"][side] = {str(k): int(v) for k, v in skipped["source"].value_counts().items()}
    ga = a[a["source"].isin(opts.geo_sources)].dropna(subset=_EXTENT + ["location"])
    gb = b[b["source"].isin(opts.geo_sources)].dropna(subset=_EXTENT + ["location"])
    for (src, loc), pa_ in ga.groupby(["source", "location"], sort=True):
        pb = gb[(gb["source"] == src) & (gb["location"] == loc)]
        if pb.empty:
            continue
        i, j, area = _box_pairs(pa_[_EXTENT].to_numpy(float), pb[_EXTENT].to_numpy(float), opts.min_overlap_m2)
        la, lb = pa_["log_id"].to_numpy(object)[i], pb["log_id"].to_numpy(object)[j]
        # pairs from one shared log are already reported by the log check
        keep = la != lb
        ida, idb = pa_["episode_id"].to_numpy(object)[i[keep]], pb["episode_id"].to_numpy(object)[j[keep]]
        for x, y, ar in zip(ida, idb, area[keep]):
            pairs.append({"source": src, "location": loc, "episode_a": x, "episode_b": y,
                          "shared_area_m2": round(float(ar), 2)})
    pairs.sort(key=lambda p: (-p["shared_area_m2"], p["episode_a"], p["episode_b"]))
    return pairs, info


def check_overlap(a: pd.DataFrame, b: pd.DataFrame, opts: OverlapOptions = OverlapOptions(),
                  paths_a: PathLoader | None = None, paths_b: PathLoader | None = None) -> dict:
    """Leakage report between episodes tables ``a`` and ``b``; ``report["overlap"]`` is the verdict.

    ``paths_a`` / ``paths_b`` load ego paths for the ``opts.path_buffer_m`` refinement.
    """
    report: dict = {"episodes_a": int(len(a)), "episodes_b": int(len(b)), "checks": list(opts.checks)}
    total = 0
    if "log" in opts.checks:
        logs = _shared_logs(a, b)
        report["shared_logs"] = logs
        total += len(logs)
    if "fingerprint" in opts.checks:
        fps = _shared_fingerprints(a, b)
        report["shared_fingerprints"] = fps
        total += len(fps)
    if "geography" in opts.checks:
        geo, info = _shared_ground(a, b, opts)
        if opts.path_buffer_m is not None and paths_a is not None and paths_b is not None:
            info["box_pairs"] = len(geo)
            geo = _refine_by_path(geo, opts, paths_a, paths_b)
            info["path_buffer_m"] = opts.path_buffer_m
        report["shared_ground"] = geo
        report["geography"] = info
        total += len(geo)
    report["overlap"] = total > 0
    return report


def format_report(report: dict, max_listed: int = 50) -> list[str]:
    """Human-readable lines, one finding per line, capped at ``max_listed`` per check."""
    lines = [f"compared {report['episodes_a']} episodes (A) with {report['episodes_b']} episodes (B)"]
    sections = (
        ("shared_logs", "shared source log", lambda r: f"log {r['source']}/{r['log_id']}: "
         f"A {','.join(r['episodes_a'][:5])}{' ...' if len(r['episodes_a']) > 5 else ''} | "
         f"B {','.join(r['episodes_b'][:5])}{' ...' if len(r['episodes_b']) > 5 else ''}"),
        ("shared_fingerprints", "identical episode content", lambda r: f"fingerprint {r['fingerprint'][:16]}: "
         f"A {','.join(r['episodes_a'])} | B {','.join(r['episodes_b'])}"),
        ("shared_ground", "overlapping ground (same location, intersecting extents)",
         lambda r: f"ground {r['source']}/{r['location']}: A {r['episode_a']} x B {r['episode_b']} "
         f"({r['shared_area_m2']} m^2 shared box"
         + (f", paths {r['path_distance_m']} m apart)" if r.get("path_distance_m") is not None else ")")),
    )
    for key, title, fmt in sections:
        if key not in report:
            continue
        rows = report[key]
        lines.append(f"{title}: {len(rows)}")
        lines.extend("  " + fmt(r) for r in rows[:max_listed])
        if len(rows) > max_listed:
            lines.append(f"  ... {len(rows) - max_listed} more")
    geo = report.get("geography")
    if geo and geo["skipped_episodes"]:
        sk = "; ".join(f"{side}: " + ", ".join(f"{n} {s}" for s, n in d.items())
                       for side, d in geo["skipped_episodes"].items())
        lines.append(f"geography not compared (no shared global frame): {sk}")
    lines.append("OVERLAP FOUND" if report["overlap"] else "no overlap")
    return lines
