"""The shared episode assembler: a source-frame log in, episode-local MD-NEX episodes out.

Every converter reads its source into a :class:`SourceLog` (10 Hz timestamps, the global
rear-axle ego track, agents, map, signals, matched camera frames, CAN columns, explanations,
all in the *source* frame) and calls :func:`assemble_episodes`, which cuts windows, moves
everything into each window's episode-local frame (origin = its first ego pose), derives the
ego columns and labels (``mdnex.sim.labels.build_ego_frames``), crops the map to the window footprint plus
``REGION_MARGIN_M``, rasterises the region once and stores a BEV crop per frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import pyarrow as pa
import shapely

from mdnex import constants as C
from mdnex.errors import MdnexError
from mdnex.format import schema as S
from mdnex.format.bev import encode_words_batch
from mdnex.format.records import CameraCalibration, EpisodeMeta, GlobalOrigin, VehicleSpec
from mdnex.geometry.se2 import to_local, wrap_angle
from mdnex.io.writer import EpisodeData
from mdnex.metrics.rules import load_rules
from mdnex.raster.region import build_region
from mdnex.sim.labels import build_ego_frames, origin_of

ASSEMBLER_VERSION = "1.0.0"
GRID_TOLERANCE_US = 5_000
"""Consecutive log timestamps must be 100 ms apart within this tolerance [us]."""
CAN_COLUMNS = ("can_steering_wheel_rad", "can_speed_mps", "can_brake", "can_throttle",
               "can_left_signal", "can_right_signal")


@dataclass
class SourceLog:
    """One source log, everything in the source (global) frame, on a 10 Hz grid.

    ``timestamps_us`` (N,) int64; ``ego_global`` (N, 4) rear-axle x, y, z [m], yaw [rad];
    ``agents``: AGENTS columns with box-centre x/y/z/yaw/vx/vy in the source frame and
    ``frame_index`` on the log grid; ``map_elements``: MAP columns minus ``geometry_wkb`` plus
    a shapely ``geometry`` (source frame); ``signals``: SIGNALS rows (source-frame stop
    points, log frame indices); ``camera``: CAMERA rows (log frame indices, JPEG bytes as in
    the source); ``can``: ``frame_index`` + ``can_*`` columns (+ ``can_interpolated``);
    ``explanations``: start_us, end_us, maneuver, action, justification.
    """

    source: str
    source_dataset: str
    source_id: str
    log_id: str
    location: str
    timestamps_us: np.ndarray
    ego_global: np.ndarray
    vehicle: VehicleSpec
    split: str = C.Split.UNASSIGNED.value
    pose_interpolated: np.ndarray | None = None
    agents: pd.DataFrame | None = None
    map_elements: pd.DataFrame | None = None
    signals: pd.DataFrame | None = None
    camera: pd.DataFrame | None = None
    camera_calibration: CameraCalibration | None = None
    can: pd.DataFrame | None = None
    explanations: pd.DataFrame | None = None
    scenario_tags: pd.DataFrame | None = None     # start_us, end_us, type (converters.common.read_scenario_tags)
    scenario_labelled: bool = False                # the source has scenario tags at all
    tags: tuple[str, ...] = ()
    source_files: tuple[str, ...] = ()
    lineage: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        where = f"{self.source}:{self.source_id}"
        ts = np.asarray(self.timestamps_us)
        if ts.ndim != 1 or not np.issubdtype(ts.dtype, np.integer):
            raise MdnexError(where, f"timestamps_us must be a 1-D integer array, got {ts.dtype} {ts.shape}")
        self.timestamps_us = ts.astype(np.int64)
        ego = np.asarray(self.ego_global, dtype=np.float64)
        if ego.shape != (len(ts), 4):
            raise MdnexError(where, f"ego_global must be ({len(ts)}, 4), got {ego.shape}")
        if len(ts) < 2:
            raise MdnexError(where, f"needs at least 2 ego poses, got {len(ts)}")
        if not np.isfinite(ego).all():
            raise MdnexError(where, f"ego track has {int((~np.isfinite(ego)).any(axis=1).sum())} non-finite poses")
        self.ego_global = ego
        dt = np.diff(self.timestamps_us)
        bad = np.abs(dt - int(C.DT_S * 1e6)) > GRID_TOLERANCE_US
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise MdnexError(where, f"timestamps are not on a 10 Hz grid (step {k} is {int(dt[k])} us)")
        if self.pose_interpolated is not None:
            pi = np.asarray(self.pose_interpolated, dtype=bool)
            if pi.shape != ts.shape:
                raise MdnexError(where, f"pose_interpolated must be ({len(ts)},), got {pi.shape}")
            self.pose_interpolated = pi
        if self.map_elements is not None and len(self.map_elements):
            for col in ("element_id", "layer", "geometry"):
                if col not in self.map_elements.columns:
                    raise MdnexError(where, f"map_elements lacks the column {col!r}")
            unknown = set(self.map_elements["layer"]) - set(C.MAP_LAYERS)
            if unknown:
                raise MdnexError(where, f"map_elements has unknown layers {sorted(unknown)}")
        if self.agents is not None and len(self.agents):
            bad_cls = set(self.agents["agent_class"]) - set(C.AGENT_CLASSES)
            if bad_cls:
                raise MdnexError(where, f"agents have unknown classes {sorted(bad_cls)}")


def _windows(n: int, window_s: float | None, stride_s: float | None) -> list[tuple[int, int]]:
    """Frame ranges [start, stop): one for the whole log, or windows of window_s every stride_s."""
    if window_s is None:
        return [(0, n)]
    if not (window_s > 0):
        raise ValueError(f"window_s must be positive, got {window_s}")
    stride_s = window_s if stride_s is None else stride_s
    if not (stride_s > 0):
        raise ValueError(f"stride_s must be positive, got {stride_s}")
    length = int(round(window_s / C.DT_S)) + 1  # a window of window_s seconds spans length frames
    step = max(1, int(round(stride_s / C.DT_S)))
    return [(s, s + length) for s in range(0, n - length + 1, step)]


def _select_frames(df: pd.DataFrame | None, start: int, stop: int) -> pd.DataFrame | None:
    if df is None or not len(df):
        return None
    fi = df["frame_index"].to_numpy()
    out = df[(fi >= start) & (fi < stop)].copy()
    out["frame_index"] = (out["frame_index"].to_numpy() - start).astype(np.int32)
    return out


class _MapIndex:
    """The log's map elements with one STRtree, built once and shared by all windows."""

    def __init__(self, elements: pd.DataFrame | None):
        self.elements = elements if elements is not None and len(elements) else None
        if self.elements is not None:
            geoms = self.elements["geometry"].to_numpy()
            if shapely.is_missing(geoms).any():
                raise ValueError("map element without geometry")
            self.geoms = shapely.force_2d(geoms)
            self.tree = shapely.STRtree(self.geoms)

    def local(self, bbox: tuple[float, float, float, float], origin: GlobalOrigin) -> pd.DataFrame:
        """Elements meeting a source-frame bbox, geometry moved into the episode-local frame."""
        if self.elements is None:
            return pd.DataFrame({"element_id": pd.Series([], dtype=str), "layer": pd.Series([], dtype=str),
                                 "geometry": pd.Series([], dtype=object)})
        idx = np.sort(self.tree.query(shapely.box(*bbox), predicate="intersects"))
        out = self.elements.iloc[idx].copy()
        c, s = np.cos(origin.yaw_rad), np.sin(origin.yaw_rad)

        def move(xy: np.ndarray) -> np.ndarray:
            dx, dy = xy[:, 0] - origin.x_m, xy[:, 1] - origin.y_m
            return np.column_stack([c * dx + s * dy, -s * dx + c * dy])

        out["geometry"] = shapely.transform(self.geoms[idx], move)
        return out


def _map_table(local: pd.DataFrame) -> pd.DataFrame | pa.Table:
    if not len(local):
        return S.MAP.empty_table()  # a typed empty table (an empty DataFrame has no binary column)
    cols = [f.name for f in S.MAP if f.name != "geometry_wkb" and f.name in local.columns]
    out = local[cols].copy()
    out["geometry_wkb"] = shapely.to_wkb(local["geometry"].to_numpy())
    for name in ("source_id",):
        if name not in out.columns:
            out[name] = out["element_id"]
    return out


def _agents_local(agents: pd.DataFrame | None, o: GlobalOrigin) -> pd.DataFrame | None:
    if agents is None:
        return None
    a = agents.copy()
    a["x_m"], a["y_m"] = to_local(a["x_m"].to_numpy(float), a["y_m"].to_numpy(float), o.x_m, o.y_m, o.yaw_rad)
    if "z_m" in a.columns:
        a["z_m"] = a["z_m"].to_numpy(float) - o.z_m
    a["yaw_rad"] = wrap_angle(a["yaw_rad"].to_numpy(float) - o.yaw_rad)
    if "vx_mps" in a.columns and "vy_mps" in a.columns:
        c, s = np.cos(o.yaw_rad), np.sin(o.yaw_rad)
        vx, vy = a["vx_mps"].to_numpy(float), a["vy_mps"].to_numpy(float)
        a["vx_mps"], a["vy_mps"] = c * vx + s * vy, -s * vx + c * vy
    return a


def _signals_local(signals: pd.DataFrame | None, o: GlobalOrigin) -> pd.DataFrame | None:
    if signals is None:
        return None
    sg = signals.copy()
    sg["stop_x_m"], sg["stop_y_m"] = to_local(sg["stop_x_m"].to_numpy(float), sg["stop_y_m"].to_numpy(float),
                                              o.x_m, o.y_m, o.yaw_rad)
    return sg


def _signal_states_per_frame(signals: pd.DataFrame | None, n: int) -> list[dict] | None:
    if signals is None or not len(signals):
        return None
    states: list[dict] = [{} for _ in range(n)]
    for fi, lane, state in zip(signals["frame_index"].to_numpy(), signals["lane_id"].astype(str),
                               signals["state"].astype(str)):
        states[int(fi)][lane] = state
    return states


def _explanation_frames(expl: pd.DataFrame | None, ts: np.ndarray) -> pd.DataFrame | None:
    """Explanation time spans [us] -> inclusive frame ranges within the window (dropped if outside)."""
    if expl is None or not len(expl):
        return None
    start = np.searchsorted(ts, expl["start_us"].to_numpy(np.int64), side="left")
    end = np.searchsorted(ts, expl["end_us"].to_numpy(np.int64), side="right") - 1
    keep = (start <= end) & (start < len(ts)) & (end >= 0)
    out = pd.DataFrame({"start_frame": start[keep].astype(np.int32), "end_frame": end[keep].astype(np.int32)})
    for col in ("maneuver", "action", "justification"):
        out[col] = expl[col].to_numpy()[keep] if col in expl.columns else None
    return out


def _fill_camera(frames: pd.DataFrame, camera: pd.DataFrame | None) -> pd.DataFrame | None:
    n = len(frames)
    has = np.zeros(n, dtype=bool)
    offset = pd.array([pd.NA] * n, dtype="Int64")
    if camera is not None and len(camera):
        camera = camera.drop_duplicates(subset=["frame_index"]).sort_values("frame_index")
        fi = camera["frame_index"].to_numpy()
        has[fi] = True
        off = np.full(n, 0, dtype=np.int64)
        off[fi] = camera["timestamp_us"].to_numpy(np.int64) - frames["timestamp_us"].to_numpy(np.int64)[fi]
        offset = pd.array(np.where(has, off, 0), dtype="Int64")
        offset[~has] = pd.NA
    frames["has_image"] = has
    frames["image_offset_us"] = offset
    return camera


def _fill_can(frames: pd.DataFrame, can: pd.DataFrame | None) -> bool:
    """Join CAN columns onto frames by frame index; returns whether any CAN value is present."""
    if can is None or not len(can):
        return False
    can = can.drop_duplicates(subset=["frame_index"]).set_index("frame_index")
    any_value = False
    for col in CAN_COLUMNS + ("can_interpolated",):
        if col in can.columns:
            vals = can[col].reindex(frames["frame_index"].to_numpy())
            frames[col] = vals.to_numpy()
            if col in CAN_COLUMNS:
                any_value |= bool(vals.notna().any())
    return any_value


def assemble_episodes(log: SourceLog, window_s: float | None = None, stride_s: float | None = None,
                      resolution_mpp: float = C.BEV_RESOLUTION_MPP) -> list:
    """Episodes of one log: the whole log, or ``window_s`` windows every ``stride_s``.

    Window episode ids are ``<source_id>-w<k:02d>``; each window's origin is its first ego
    pose. A log shorter than one window yields no episode. Returns ``EpisodeData`` list.
    """

    where = f"{log.source}:{log.source_id}"
    n_log = len(log.timestamps_us)
    try:
        windows = _windows(n_log, window_s, stride_s)
    except ValueError as e:
        raise MdnexError(where, str(e)) from None
    try:
        maps = _MapIndex(log.map_elements)
    except (ValueError, shapely.errors.GEOSException) as e:
        raise MdnexError(where, f"bad map geometry ({e})") from None
    episodes = []
    for k, (start, stop) in enumerate(windows):
        eid = log.source_id if window_s is None else f"{log.source_id}-w{k:02d}"
        try:
            episodes.append(EpisodeData(**_assemble_window(log, maps, eid, start, stop, window_s, stride_s,
                                                           resolution_mpp)))
        except MdnexError:
            raise
        except (ValueError, KeyError, TypeError, shapely.errors.GEOSException) as e:
            raise MdnexError(f"{where} episode {eid}", f"cannot assemble ({type(e).__name__}: {e})") from None
    return episodes


def window_scenario(log: SourceLog, ts: np.ndarray) -> str:
    """The scenario type of a window with frame times ``ts`` [us]: the tagged interaction that
    overlaps its judged part (all but the last ``SCENARIO_TAIL_S``) by at least
    ``SCENARIO_MIN_OVERLAP_S`` (the longest overlap wins); else ``nominal`` for a tagged source and
    ``unlabelled`` for one without tags."""
    if not log.scenario_labelled:
        return C.SCENARIO_UNLABELLED
    tags = log.scenario_tags
    if tags is None or not len(tags):
        return C.SCENARIO_NOMINAL
    t0, t1 = int(ts[0]), int(ts[-1] - round(C.SCENARIO_TAIL_S * 1e6))
    inter = tags[tags["type"] != C.SCENARIO_NOMINAL]
    overlap = (np.minimum(inter["end_us"].to_numpy(np.int64), t1)
               - np.maximum(inter["start_us"].to_numpy(np.int64), t0))
    if not len(overlap) or overlap.max() < C.SCENARIO_MIN_OVERLAP_S * 1e6:
        return C.SCENARIO_NOMINAL
    return str(inter["type"].iloc[int(np.argmax(overlap))])


def _assemble_window(log: SourceLog, maps: _MapIndex, eid: str, start: int, stop: int,
                     window_s, stride_s, resolution_mpp: float) -> dict:
    ts = log.timestamps_us[start:stop]
    g = log.ego_global[start:stop]
    origin = origin_of(g[:, 0], g[:, 1], g[:, 2], g[:, 3])
    frames, route = build_ego_frames(ts, g[:, 0], g[:, 1], g[:, 2], g[:, 3], origin, log.vehicle.wheelbase_m,
                                     load_rules().rollout)
    if log.pose_interpolated is not None:
        frames["pose_interpolated"] = log.pose_interpolated[start:stop]
    has_can = _fill_can(frames, _select_frames(log.can, start, stop))
    camera = _fill_camera(frames, _select_frames(log.camera, start, stop))

    margin = C.REGION_MARGIN_M
    gbox = (g[:, 0].min() - margin, g[:, 1].min() - margin, g[:, 0].max() + margin, g[:, 1].max() + margin)
    local_map = maps.local(gbox, origin)
    x, y, yaw = frames["x_m"].to_numpy(), frames["y_m"].to_numpy(), frames["yaw_rad"].to_numpy()
    lbox = (x.min() - margin, y.min() - margin, x.max() + margin, y.max() + margin)
    signals = _signals_local(_select_frames(log.signals, start, stop), origin)
    stops = None
    if signals is not None and len(signals):
        stops = signals[["lane_id", "stop_x_m", "stop_y_m"]]
    region = build_region(local_map, lbox, resolution_mpp, route_xy=np.column_stack([x, y]), signal_stops=stops)
    words = region.crops_words(x, y, yaw, _signal_states_per_frame(signals, len(frames)))
    n_layers = len(region.layers)
    # binary columns go straight to Arrow: the pandas route copies them through a thread pool
    bev = pa.table({"frame_index": pa.array(np.arange(len(frames), dtype=np.int32)),
                    "bev": pa.array(encode_words_batch(words, n_layers), type=pa.binary())},  # packed, no unpack
                   schema=S.BEV)

    lineage = dict(log.lineage)
    lineage["assembler"] = {"version": ASSEMBLER_VERSION, "bev_resolution_mpp": float(resolution_mpp),
                            "window_s": window_s, "stride_s": stride_s, "log_frames": [int(start), int(stop)]}
    meta = EpisodeMeta(
        episode_id=eid, source=log.source, source_dataset=log.source_dataset, source_id=log.source_id,
        log_id=log.log_id, location=log.location, start_timestamp_us=int(ts[0]), origin=origin,
        vehicle=log.vehicle, split=log.split, window_start_frame=int(start), tags=tuple(log.tags),
        scenario=window_scenario(log, ts), source_files=tuple(log.source_files), camera=log.camera_calibration,
        has_can=has_can, lineage=lineage)
    tables = {"frames": frames, "route": route, "map": _map_table(local_map), "bev": bev}
    agents = _agents_local(_select_frames(log.agents, start, stop), origin)
    if agents is not None:
        tables["agents"] = agents
    if signals is not None:
        tables["signals"] = signals
    if camera is not None:
        tables["camera"] = pa.table({"frame_index": pa.array(camera["frame_index"].to_numpy(np.int32)),
                                     "timestamp_us": pa.array(camera["timestamp_us"].to_numpy(np.int64)),
                                     "source_file": pa.array(camera["source_file"].astype(str).tolist(),
                                                             type=pa.string()),
                                     "jpeg": pa.array(camera["jpeg"].tolist(), type=pa.binary())},
                                    schema=S.CAMERA)
    expl = _explanation_frames(log.explanations, ts)
    if expl is not None:
        tables["explanations"] = expl
    return {"meta": meta, "tables": tables, "region": region.to_arrays()}
