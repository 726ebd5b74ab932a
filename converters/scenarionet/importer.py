"""ScenarioNet "SD" scenarios -> ``SourceLog`` -> MD-NEX episodes.

A ScenarioNet dataset folder holds ``dataset_summary.pkl`` ({file name: metadata}),
``dataset_mapping.pkl`` ({file name: sub-folder}) and one pickle per scenario; a folder
with only ``sd_*.pkl`` files is read too. Every pickle goes through the restricted
unpickler. Positions: nuScenes-derived scenarios log the ego at the nuScenes ego pose (rear
axle, from CAN ``pose``), Waymo-derived ones at the SDC box centre (shifted back 0.3 x box
length). The nuScenes-derived ego box has length and width swapped (1.73 x 4.08 m); it is
detected (width > length) and fixed, and the fix is recorded in the lineage. nuScenes-derived
egos run on the CAN clock and are put on the agents' clock (``clock.py``); their solid white
lines are the drivable-area boundary and become road edges plus a derived drivable area. Every
ego track goes through the plausibility check (``converters/plausibility.py``). Episode ids are
``sn-<dataset>-<scenario id>``; ``source_id`` is the scenario id.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from pathlib import Path

import numpy as np
import pandas as pd
import shapely

from mdnex import constants as C
from mdnex.converters import plausibility
from mdnex.converters.assemble import SourceLog, assemble_episodes
from mdnex.converters.common import finalize_dataset, portable_source_paths, run_and_record
from mdnex.converters.nuscenes.classes import agent_class
from mdnex.converters.scenarionet import clock
from mdnex.converters.scenarionet.unpickle import load
from mdnex.converters.summary import ConversionSummary
from mdnex.converters.waymo import mapping as WM
from mdnex.converters.waymo.log import agents_frame, ego_track, waymo_vehicle
from mdnex.errors import MdnexError
from mdnex.format.records import VehicleSpec
from mdnex.io.writer import DatasetWriter, EpisodeData

SUMMARY_FILE = "dataset_summary.pkl"
MAPPING_FILE = "dataset_mapping.pkl"
KMH_TO_MPS = 1 / 3.6
MAX_LISTED_FRAMES = 50
"""At most this many implausible frames are listed in the lineage (``n_frames`` counts all)."""
TRACK_CLASSES = {"VEHICLE": "vehicle", "PEDESTRIAN": "pedestrian", "CYCLIST": "cyclist",
                 "TRAFFIC_CONE": "traffic_cone", "TRAFFIC_BARRIER": "barrier"}
"""SD track type -> agent class; nuScenes-derived tracks with a category use the nuScenes class map."""
DRIVABLE_BOUNDARY_TYPE = "ROAD_LINE_SOLID_SINGLE_WHITE"
"""In nuScenes-derived SD maps this type is the drivable-area boundary (the rings of the union
of the nuScenes ``drivable_area`` polygons), not a painted line."""
SIGNAL_NAMES = {"LANE_STATE_UNKNOWN": "unknown", "LANE_STATE_ARROW_STOP": "red", "LANE_STATE_ARROW_CAUTION": "yellow",
                "LANE_STATE_ARROW_GO": "green", "LANE_STATE_STOP": "red", "LANE_STATE_CAUTION": "yellow",
                "LANE_STATE_GO": "green", "LANE_STATE_FLASHING_STOP": "flashing_red",
                "LANE_STATE_FLASHING_CAUTION": "flashing_yellow", "TRAFFIC_LIGHT_RED": "red",
                "TRAFFIC_LIGHT_YELLOW": "yellow", "TRAFFIC_LIGHT_GREEN": "green", "TRAFFIC_LIGHT_UNKNOWN": "unknown"}


# --- dataset folder -------------------------------------------------------------------------
def scenario_files(root: str | os.PathLike) -> list[Path]:
    """Scenario pickles of a ScenarioNet folder (from its summary + mapping, else ``*.pkl``)."""
    root = Path(root)
    if not root.is_dir():
        raise MdnexError(root, "not a folder")
    summary_path = root / SUMMARY_FILE
    if summary_path.exists():
        summary = load(summary_path)
        if not isinstance(summary, dict):
            raise MdnexError(summary_path, "dataset summary is not a dict of file names")
        mapping = load(root / MAPPING_FILE) if (root / MAPPING_FILE).exists() else {}
        if not isinstance(mapping, dict):
            raise MdnexError(root / MAPPING_FILE, "dataset mapping is not a dict of file names")
        out = []
        for name in summary:
            rel = Path(str(mapping.get(name, ""))) / str(name)
            if rel.is_absolute() or ".." in rel.parts:
                raise MdnexError(summary_path, f"unsafe scenario path {str(rel)!r}")
            out.append(root / rel)
        return out
    found = sorted(p for p in root.rglob("*.pkl") if p.name not in (SUMMARY_FILE, MAPPING_FILE))
    if not found:
        raise MdnexError(root, f"no {SUMMARY_FILE} and no scenario .pkl files")
    return found


# --- one scenario -----------------------------------------------------------------------------
def _xy(geom) -> np.ndarray:
    """(N, 2) from mixed list / tuple / ndarray geometry (nuScenes- and Waymo-derived files differ)."""
    arr = np.asarray(geom, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] < 2:
        return np.zeros((0, 2))
    return arr[:, :2]


def _fixed_ego_size(state: dict, ok: np.ndarray) -> tuple[float, float, float, dict | None]:
    """Median ego (length, width, height) and the swap record when width > length."""
    def med(key, default):
        v = np.asarray(state.get(key, []), float).reshape(-1)
        v = v[:len(ok)][ok[:len(v)]] if len(v) else v
        v = v[np.isfinite(v) & (v > 0)]
        return float(np.median(v)) if len(v) else default

    length, width = med("length", C.DEFAULT_VEHICLE_LENGTH_M), med("width", C.DEFAULT_VEHICLE_WIDTH_M)
    height = med("height", 1.56)
    if width > length:
        fix = {"quirk": "ego length/width swapped (nuScenes (w, l, h) order read as (l, w, h))",
               "from_length_width_m": [length, width], "to_length_width_m": [width, length]}
        return width, length, height, fix
    return length, width, height, None


def _drivable_area(boundaries: list[tuple[str, np.ndarray]]) -> list[tuple[str, object]]:
    """Drivable-area polygons (source frame, metres) enclosed by the closed boundary rings.

    The rings are the exterior and interior rings of one polygon union, so they never cross
    and an even-odd fill (symmetric difference of the ring polygons) restores the area, holes
    and islands in holes included; open boundary pieces enclose nothing and are left out.
    Returns (feature id of each polygon's exterior ring, polygon) pairs.
    """
    closed = [(fid, p) for fid, p in boundaries if len(p) >= 4 and np.allclose(p[0], p[-1])]
    if not closed:
        return []
    rings = np.array([shapely.make_valid(shapely.Polygon(p)) for _, p in closed], dtype=object)
    area = functools.reduce(shapely.symmetric_difference, rings)
    parts = [g for g in shapely.get_parts(area) if g.geom_type == "Polygon" and g.area > 0]
    ids, ring_area = np.array([fid for fid, _ in closed], dtype=object), shapely.area(rings)
    out = []
    for g in parts:
        holds = shapely.contains(rings, shapely.point_on_surface(g))   # its exterior: the smallest ring around it
        out.append((str(ids[holds][np.argmin(ring_area[holds])]) if holds.any() else str(ids[0]), g))
    return out


def _map_elements(features: dict, nuscenes_derived: bool) -> tuple[pd.DataFrame, dict]:
    rows, report = [], {"by_type": {}, "skipped": 0, "lane_polygons": 0}
    boundaries: list[tuple[str, np.ndarray]] = []

    def add(fid, layer, geom, **kw):
        rows.append({"element_id": fid, "layer": layer, "source_id": kw.pop("source_id", fid), "geometry": geom,
                     "speed_limit_mps": kw.get("speed_limit_mps", np.nan), "lane_type": kw.get("lane_type"),
                     "line_type": kw.get("line_type"), "entry_ids": kw.get("entry_ids", []),
                     "exit_ids": kw.get("exit_ids", []), "left_neighbor_ids": kw.get("left", []),
                     "right_neighbor_ids": kw.get("right", []),
                     "attributes_json": json.dumps(kw.get("attributes", {}), sort_keys=True, default=str)})

    for fid, f in features.items():
        fid = str(fid)
        typ = str(f.get("type", "")) if isinstance(f, dict) else ""
        report["by_type"][typ] = report["by_type"].get(typ, 0) + 1
        if typ.startswith("LANE"):
            pts = _xy(f.get("polyline", []))
            if len(pts) < 2:
                report["skipped"] += 1
                continue
            kmh, mph = f.get("speed_limit_kmh"), f.get("speed_limit_mph")
            speed = np.nan
            if not nuscenes_derived:
                if mph is not None and float(mph) > 0:
                    speed = float(mph) * WM.MPH_TO_MPS
                elif kmh is not None and float(kmh) > 0:
                    speed = float(kmh) * KMH_TO_MPS
            ids = lambda xs: [str(x) for x in (xs or [])]  # noqa: E731
            nbr = lambda xs: [str(n.get("feature_id")) for n in (xs or []) if isinstance(n, dict)]  # noqa: E731
            bnd = lambda xs: [{"feature_id": str(b.get("boundary_feature_id")),  # noqa: E731
                               "start": int(b.get("lane_start_index", 0)), "end": int(b.get("lane_end_index", 0)),
                               "type": str(b.get("boundary_type", ""))}
                              for b in (xs or []) if isinstance(b, dict)]
            add(fid, "lane_centerline", shapely.linestrings(pts), speed_limit_mps=speed,
                lane_type=typ[len("LANE_"):].lower() or "undefined", entry_ids=ids(f.get("entry_lanes")),
                exit_ids=ids(f.get("exit_lanes")), left=nbr(f.get("left_neighbor")), right=nbr(f.get("right_neighbor")),
                attributes={"interpolating": bool(f.get("interpolating", False)), "sd_type": typ,
                            "left_boundaries": bnd(f.get("left_boundaries")),
                            "right_boundaries": bnd(f.get("right_boundaries"))})
            poly = _xy(f.get("polygon", []))
            if len(poly) >= 3:
                report["lane_polygons"] += 1
                add(f"{fid}#polygon", "lane_polygon", shapely.make_valid(shapely.polygons(poly)), source_id=fid,
                    attributes={"sd_type": typ})
        elif typ.startswith("ROAD_LINE") or typ.startswith("ROAD_EDGE"):
            pts = _xy(f.get("polyline", []))
            if len(pts) < 2:
                report["skipped"] += 1
                continue
            if nuscenes_derived and typ == DRIVABLE_BOUNDARY_TYPE:
                add(fid, "road_edge", shapely.linestrings(pts), line_type="boundary", attributes={"sd_type": typ})
                boundaries.append((fid, pts))
            elif typ.startswith("ROAD_LINE"):
                lt = typ[len("ROAD_LINE_"):].lower() or "unknown"
                add(fid, WM.road_line_layer(lt), shapely.linestrings(pts), line_type=lt)
            else:
                add(fid, "road_edge", shapely.linestrings(pts), line_type=typ[len("ROAD_EDGE_"):].lower() or "unknown")
        elif typ in ("CROSSWALK", "SPEED_BUMP", "DRIVEWAY"):
            poly = _xy(f.get("polygon", []))
            if len(poly) < 3:
                report["skipped"] += 1
                continue
            add(fid, typ.lower(), shapely.polygons(poly))
        elif typ == "STOP_SIGN":
            pos = np.asarray(f.get("position", []), float).reshape(-1)
            if len(pos) < 2:
                report["skipped"] += 1
                continue
            add(fid, "stop_sign", shapely.points(pos[0], pos[1]),
                attributes={"controlled_lane_ids": [str(x) for x in f.get("lane", []) or []]})
        else:
            report["skipped"] += 1
    if boundaries:
        drivable = _drivable_area(boundaries)
        for k, (src, poly) in enumerate(drivable):
            add(f"drivable_area#{k}", "drivable_area", poly, source_id=src,
                attributes={"derived": "even-odd fill of the closed drivable-area boundary rings",
                            "sd_type": DRIVABLE_BOUNDARY_TYPE})
        report["drivable_area"] = {"boundaries": len(boundaries), "polygons": len(drivable),
                                   "area_m2": round(float(sum(p.area for _, p in drivable)), 1)}
    df = pd.DataFrame(rows, columns=WM.MAP_COLUMNS)
    if not nuscenes_derived and report["lane_polygons"] == 0:
        # Waymo-derived SD maps have no lane polygons; derive them as for WOMD Scenarios.
        df = WM.add_lane_polygons(df)
        report["lane_polygons_derived"] = int((df["layer"] == "lane_polygon").sum())
    return df, report


def _signals(dyn: dict, t_src: np.ndarray, grid: np.ndarray) -> pd.DataFrame:
    frames, lanes, states, sx, sy = [], [], [], [], []
    for _, d in (dyn or {}).items():
        if not isinstance(d, dict):
            continue
        seq = (d.get("state") or {}).get("object_state") or []
        stop = np.asarray(d.get("stop_point", [np.nan, np.nan]), float).reshape(-1)
        lane = str(d.get("lane"))
        for step, s in enumerate(seq[:len(t_src)]):
            if s is None:
                continue
            fi = int(np.clip(round((t_src[step] - grid[0]) / 1e5), 0, len(grid) - 1))
            if abs(grid[fi] - t_src[step]) > 50_000:
                continue
            frames.append(fi)
            lanes.append(lane)
            states.append(SIGNAL_NAMES.get(str(s), "unknown"))
            sx.append(stop[0] if len(stop) > 0 else np.nan)
            sy.append(stop[1] if len(stop) > 1 else np.nan)
    return pd.DataFrame({"frame_index": np.asarray(frames, np.int32), "lane_id": lanes, "state": states,
                         "stop_x_m": np.asarray(sx, float), "stop_y_m": np.asarray(sy, float)})


def _need(d: dict, key: str, where: str):
    if not isinstance(d, dict) or key not in d:
        raise MdnexError(where, f"scenario lacks {key!r}")
    return d[key]


def scenario_to_source_log(sd: dict, where: str, source_file: str = ""):
    """A ``SourceLog`` from one SD scenario dict."""
    meta = _need(sd, "metadata", where)
    tracks = _need(sd, "tracks", where)
    sid = str(meta.get("scenario_id") or sd.get("id") or Path(source_file).stem)
    dataset = str(meta.get("dataset", "unknown")).lower()
    nuscenes_derived = dataset.startswith("nuscenes")
    sdc_id = str(_need(meta, "sdc_id", where))
    if sdc_id not in tracks:
        raise MdnexError(where, f"scenario {sid}: sdc_id {sdc_id!r} is not among the tracks")
    ts = np.asarray(meta.get("ts", []), np.float64).reshape(-1)
    T = int(sd.get("length", len(ts)) or len(ts))
    if len(ts) != T or T < 2:
        raise MdnexError(where, f"scenario {sid}: {len(ts)} timestamps for length {T}")
    t_src = np.round(ts * 1e6).astype(np.int64)
    if np.any(np.diff(t_src) <= 0):
        raise MdnexError(where, f"scenario {sid}: timestamps are not increasing")

    def arrays(tr: dict, tid: str):
        st = _need(tr, "state", f"{where}: track {tid}")
        pos = np.asarray(_need(st, "position", f"{where}: track {tid}"), np.float64)
        if pos.ndim != 2 or pos.shape[0] != T:
            raise MdnexError(where, f"scenario {sid}: track {tid} position has shape {pos.shape}, expected ({T}, 2|3)")
        pos = np.column_stack([pos[:, :2], pos[:, 2] if pos.shape[1] > 2 else np.zeros(T)])
        vel = np.asarray(st.get("velocity", np.zeros((T, 2))), np.float64).reshape(T, -1)
        size = {k: np.broadcast_to(np.asarray(st.get(k, np.nan), np.float64).reshape(-1)[:T], (T,)) for k in
                ("length", "width", "height")}
        return (pos, np.asarray(st.get("heading", np.zeros(T)), np.float64).reshape(T),
                vel[:, :2], np.asarray(st.get("valid", np.ones(T)), np.float64).reshape(T) > 0.5, size)

    pos, heading, _, ok, _ = arrays(tracks[sdc_id], sdc_id)
    length, width, height, swap = _fixed_ego_size(tracks[sdc_id]["state"], ok)
    clock_report, from_tail = None, np.zeros(T, bool)
    if nuscenes_derived and ok.all():
        # the pickle has no ego timestamps: measure the CAN clock from its tail (see clock.py)
        m = clock.measure_can_step(ts, pos[:, :2], heading)
        if m is None:
            clock_report = {"realigned": False, "reason": "no measurable CAN tail (no backward step near the end)"}
        else:
            pos, heading, from_tail, clock_report = clock.realign(ts, pos, heading, m)
    if nuscenes_derived:
        # The nuScenes ego pose is the rear-axle centre already; use the Renault Zoe geometry.
        vehicle = VehicleSpec(length_m=length, width_m=width, height_m=height)
        offset, reference = 0.0, "nuScenes ego pose (rear-axle centre), no offset"
    else:
        vehicle = waymo_vehicle(length, width, height)
        offset, reference = vehicle.rear_axle_to_center_m, "SDC box centre shifted back 0.3 x box length"
    grid, ex, ey, ez, eyaw, einterp = ego_track(t_src, pos[:, 0], pos[:, 1], pos[:, 2], heading, ok, offset,
                                                f"{where}: scenario {sid}")
    einterp = einterp | from_tail[:len(einterp)]
    motion = plausibility.implausible_frames(grid, ex, ey, eyaw)
    ids, classes, vals, valid = [], [], {k: [] for k in ("x_m", "y_m", "z_m", "yaw_rad", "length_m", "width_m",
                                                          "height_m", "vx_mps", "vy_mps")}, []
    for tid, tr in tracks.items():
        if str(tid) == sdc_id:
            continue
        p, h, v, okk, size = arrays(tr, str(tid))
        sd_type = str(tr.get("type", "UNKNOWN"))
        cat = str((tr.get("metadata") or {}).get("type", "")) if nuscenes_derived else ""
        cls = agent_class(cat) if cat else TRACK_CLASSES.get(sd_type, "other")
        ids.append(str(tid))
        classes.append((cls, cat or sd_type))
        for k, arr in (("x_m", p[:, 0]), ("y_m", p[:, 1]), ("z_m", p[:, 2]), ("yaw_rad", h),
                       ("length_m", size["length"]), ("width_m", size["width"]), ("height_m", size["height"]),
                       ("vx_mps", v[:, 0]), ("vy_mps", v[:, 1])):
            vals[k].append(arr)
        valid.append(okk)
    if ids:
        agents = agents_frame(ids, classes, t_src, grid, {k: np.stack(v) for k, v in vals.items()}, np.stack(valid))
        if nuscenes_derived:
            # SD files interpolate nuScenes keyframe boxes 2 Hz -> 10 Hz; only keyframes are observed.
            agents["interpolated"] = (agents["frame_index"].to_numpy() % 5) != 0
    else:
        agents = None
    map_df, map_report = _map_elements(sd.get("map_features") or {}, nuscenes_derived)
    signals = _signals(sd.get("dynamic_map_states") or {}, t_src, grid)
    lineage = {"labels": "inverse-rollout-model", "ego_reference": reference,
               "scenarionet": {"version": str(sd.get("version", "")), "dataset": dataset,
                               "coordinate": str(meta.get("coordinate", "")), "sdc_id": sdc_id,
                               "source_file": str(meta.get("source_file", "")), "n_source_steps": T,
                               "n_tracks": len(tracks), "scenario_id": sid},
               "map_features": map_report,
               "plausibility": {**{k: v[:MAX_LISTED_FRAMES] if isinstance(v, list) else v for k, v in motion.items()},
                                "n_frames": len(motion["frames"])}}
    if clock_report is not None:
        lineage["ego_clock"] = clock_report
    if nuscenes_derived:
        lineage["speed_limits"] = "ScenarioNet nuScenes lanes carry a filler speed limit; dropped"
        lineage["agents_interpolated"] = "keyframes every 5th frame; others interpolated by ScenarioNet"
    if swap:
        lineage["ego_size_fix"] = swap
    tags = ["scenarionet", dataset] + (["traffic_lights"] if len(signals) else [])
    tags += [clock.TAG] if clock_report and clock_report["realigned"] else []
    tags += [plausibility.TAG] if motion["frames"] else []
    location = str(meta.get("map") or "unknown")
    return SourceLog(
        source="scenarionet", source_dataset=f"scenarionet-{dataset}", source_id=f"sn-{dataset}-{sid}",
        log_id=sid, location=location, timestamps_us=grid - grid[0],
        ego_global=np.column_stack([ex, ey, ez, eyaw]), vehicle=vehicle, pose_interpolated=einterp,
        agents=agents, map_elements=map_df if len(map_df) else None, signals=signals if len(signals) else None,
        tags=tuple(tags), source_files=portable_source_paths((source_file,)) if source_file else (),
        lineage=lineage)


def convert_file(path: str, out_dir: str, command: str, window_s: float | None, stride_s: float | None) -> list[str]:
    """Load, assemble and write one scenario file; returns the written episode ids."""
    sd = load(path)
    if not isinstance(sd, dict):
        raise MdnexError(path, f"scenario pickle holds a {type(sd).__name__}, expected a dict")
    log = scenario_to_source_log(sd, path, path)
    episodes = [_finish_episode(ep, log) for ep in assemble_episodes(log, window_s, stride_s)]
    return DatasetWriter(out_dir, command).write_item(path, episodes)


def _finish_episode(ep: EpisodeData, log: SourceLog) -> EpisodeData:
    """Set an assembled episode's ``source_id`` to the scenario id and scope ``implausible_motion``.

    The episode id stays ``sn-<dataset>-<scenario id>[-wNN]`` (the assembler names episodes after
    ``SourceLog.source_id``). A window keeps the plausibility tag only if it holds a flagged step
    (frames f - 1 and f both inside it), or if the lineage list of flagged frames was cut short.
    """
    meta, rep = ep.meta, log.lineage["plausibility"]
    tags = meta.tags
    if plausibility.TAG in tags and len(rep["frames"]) == rep["n_frames"]:
        start, stop = meta.window_start_frame, meta.window_start_frame + len(ep.tables["frames"])
        if not any(start < f < stop for f in rep["frames"]):
            tags = tuple(t for t in tags if t != plausibility.TAG)
    ep.meta = dataclasses.replace(meta, source_id=log.lineage["scenarionet"]["scenario_id"], tags=tags)
    return ep


def convert_scenarionet(input_dir: str | os.PathLike, out_dir: str | os.PathLike, workers: int = 1,
                        window_s: float | None = None, stride_s: float | None = None, quiet: bool = True,
                        command: str = "mdnex convert scenarionet") -> ConversionSummary:
    """Import a ScenarioNet folder into the dataset at ``out_dir`` (create or resume)."""
    writer = DatasetWriter(out_dir, command, params={"converter": "scenarionet", "window_s": window_s,
                                                     "stride_s": stride_s})
    files = [str(p.resolve()) for p in scenario_files(input_dir)]
    with writer.exclusive():
        todo = [f for f in files if not writer.is_done(f)]
        fn = functools.partial(convert_file, out_dir=str(out_dir), command=command, window_s=window_s,
                               stride_s=stride_s)
        converted, n_eps, failed = run_and_record(writer, fn, todo, workers=workers,
                                                  desc=None if quiet else "scenarionet", quiet=quiet)
        manifest = finalize_dataset(writer)
    return ConversionSummary("scenarionet", items=len(files), converted=converted, skipped=len(files) - len(todo),
                             failed=failed, episodes_written=n_eps, manifest=manifest)
