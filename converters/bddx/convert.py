"""BDD-X conversion driver: annotation CSV (+ videos, info files, split files) -> MD-NEX episodes.

Work item = one CSV row with a video (``<video id>-l<line>``): its clip is decoded, resampled to
10 Hz and, with the BDD100K info file of the video, turned into an episode with an ego track in a
local tangent plane (:mod:`mdnex.converters.bddx.info`). BDD-X has no map and no agents: the
episodes carry ``has_map: false`` in their lineage, an empty map table and no BEV crops (absent,
not blank), and no region raster; the closed-loop evaluator refuses them, open-loop and
explanation scoring take them.

A row whose video is not given (no ``--videos``), or has no info file, is an *annotation-only
record*: its actions go to ``bddx_annotations.parquet`` (every clip's actions with time spans,
split and status) and are counted apart from the episodes. A missing or unreadable video is a
failed ledger entry with a one-line reason; a rerun converts only the failed and new rows.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from mdnex import constants as C
from mdnex.converters.assemble import (
    ASSEMBLER_VERSION,
    SourceLog,
    _explanation_frames,
    _fill_camera,
    _select_frames,
    _windows,
    window_scenario,
)
from mdnex.converters.bddx.annotations import (
    DEFECT_KINDS,
    AnnotationFile,
    ClipAnnotation,
    read_annotations,
    read_splits,
)
from mdnex.converters.bddx.info import ego_track, read_info
from mdnex.converters.bddx.video import find_video, read_video
from mdnex.converters.common import (
    explanations_for,
    finalize_dataset,
    is_synthetic,
    portable_source_paths,
    read_scenario_tags,
    run_and_record,
)
from mdnex.converters.summary import ConversionSummary
from mdnex.errors import MdnexError
from mdnex.format import schema as S
from mdnex.format.records import EpisodeMeta, VehicleSpec
from mdnex.io.atomic import AtomicFile
from mdnex.io.writer import DatasetWriter, EpisodeData
from mdnex.metrics.rules import load_rules
from mdnex.sim.labels import build_ego_frames, origin_of

CONVERTER_VERSION = "1.0.0"
SOURCE = "bddx"
ANNOTATIONS_TABLE = "bddx_annotations.parquet"
"""At the dataset root: every CSV clip's valid actions, with the episode they went to (or none)."""
ANNOTATIONS_SCHEMA = pa.schema([
    ("record_id", pa.string()), ("video_id", pa.string()), ("csv_line", pa.int32()), ("split", pa.string()),
    ("status", pa.string()),            # episode | annotation_only
    ("reason", pa.string()),            # why annotation-only (null for episodes)
    ("episode_ids", pa.list_(pa.string())),
    ("action_index", pa.int32()),       # the CSV answer number, 1..15
    ("start_s", pa.float64()), ("end_s", pa.float64()),
    ("maneuver", pa.string()), ("action", pa.string()), ("justification", pa.string()),
])
NO_VIDEOS = "no --videos folder given"
NO_INFO = "no BDD100K info file for the video (camera frames need an ego track)"
LOCATION = "unknown"
"""BDD-X does not name the city; info files give coordinates only."""

_MANEUVER_PATTERNS = (
    ("stop", r"\bstop|\bstopped|\bstationary|\bwaits?\b|\bwaiting|\bparked|\bidl"),
    ("lane_change_left", r"(change|merg|switch|veer|mov)\w*\b.*\bleft lane|\bleft lane\b.*(change|merg)"),
    ("lane_change_right", r"(change|merg|switch|veer|mov)\w*\b.*\bright lane|\bright lane\b.*(change|merg)"),
    ("turn_left", r"\bturn\w*\b.*\bleft|\bleft turn"),
    ("turn_right", r"\bturn\w*\b.*\bright|\bright turn"),
    ("slow", r"\bslow|\bdecelerat|\bbrak"),
    ("accelerate", r"\baccelerat|\bspeed\w* up|\bstarts? (to )?mov|\bpulls? (away|out|forward)"),
    ("cruise", r"\bsteady|\bconstant|\bcruis|\bdriv|\bmov|\btravel|\bproceed|\bcontinu"),
)


def maneuver_of(action: str) -> str:
    """The manoeuvre an action text states (the explanations table vocabulary), or ``""``."""
    t = action.lower()
    for name, pat in _MANEUVER_PATTERNS:
        if re.search(pat, t):
            return name
    return ""


@dataclass(frozen=True)
class Inputs:
    """Where the clip files are: the CSV, and the optional video / info / split folders."""

    annotations: str
    videos: str | None = None
    info: str | None = None
    splits: str | None = None


def _explanations(clip: ClipAnnotation, t0_us: int) -> pd.DataFrame:
    return pd.DataFrame({
        "start_us": [int(t0_us + round(a.start_s * 1e6)) for a in clip.actions],
        "end_us": [int(t0_us + round(a.end_s * 1e6)) for a in clip.actions],
        "maneuver": [maneuver_of(a.action) for a in clip.actions],
        "action": [a.action for a in clip.actions], "justification": [a.justification for a in clip.actions]},
        columns=["start_us", "end_us", "maneuver", "action", "justification"])


def clip_log(clip: ClipAnnotation, video_path: Path, info_path: Path, split: str, source_dataset: str,
             scenario_tags: pd.DataFrame | None, vehicle: VehicleSpec | None = None) -> SourceLog:
    """The clip as a :class:`SourceLog` (tangent-plane ego track, 10 Hz JPEG frames, explanations)."""
    info = read_info(info_path)
    frames = read_video(video_path, max_s=(info.end_us - info.start_us) / 1e6 if info.end_us > info.start_us
                        else None)
    t0 = int(info.start_us)
    n = len(frames.jpeg)
    ts = t0 + np.arange(n, dtype=np.int64) * int(round(C.DT_S * 1e6))
    track = ego_track(info, ts)
    on = np.flatnonzero(track.inside)
    if len(on) < 2:
        raise MdnexError(info_path, f"the GPS fixes cover {len(on)} of the video's {n} frames at 10 Hz")
    a, b = int(on[0]), int(on[-1]) + 1
    fi = np.arange(b - a, dtype=np.int32)
    camera = pd.DataFrame({"frame_index": fi, "timestamp_us": t0 + frames.offset_us[a:b],
                           "source_file": "/".join(video_path.parts[-2:]), "jpeg": frames.jpeg[a:b]})
    ego = np.column_stack([track.x_m[a:b], track.y_m[a:b], np.zeros(b - a), track.yaw_rad[a:b]])
    lineage = {
        "converter": {"name": "bddx", "version": CONVERTER_VERSION},
        "has_map": False,
        "bev": "absent (no map)",
        "projection": {"kind": "enu-tangent-plane", "ellipsoid": "WGS84", "about": "first fix",
                       "origin_lat_deg": track.origin_deg[0], "origin_lon_deg": track.origin_deg[1],
                       "interpolation": "cubic Hermite through fixes with their speed/course velocity"},
        "info": {"fix_source": info.fix_source, "fixes": int(len(info.fix_t_us)), "gyro": int(len(info.gyro_t_us)),
                 "accelerometer": int(len(info.accel_t_us))},
        "video": {"fps": frames.fps, "width_px": frames.width_px, "height_px": frames.height_px,
                  "decoded_frames": frames.decoded, "kept_from_frame": a, "jpeg": "re-encoded (inter-coded source)"},
        "csv_line": clip.line,
    }
    files = portable_source_paths((str(video_path), str(info_path)))
    return SourceLog(source=SOURCE, source_dataset=source_dataset, source_id=clip.record_id, log_id=clip.video_id,
                     location=LOCATION, timestamps_us=ts[a:b], ego_global=ego, vehicle=vehicle or VehicleSpec(),
                     split=split, camera=camera, explanations=_explanations(clip, t0),
                     scenario_tags=explanations_for(scenario_tags, clip.video_id),
                     scenario_labelled=scenario_tags is not None, source_files=files, lineage=lineage)


def assemble_mapless(log: SourceLog, window_s: float | None = None, stride_s: float | None = None) -> list:
    """Episodes of a log without map or agents: ego columns, camera, explanations; no BEV, no region."""
    where = f"{log.source}:{log.source_id}"
    try:
        windows = _windows(len(log.timestamps_us), window_s, stride_s)
    except ValueError as e:
        raise MdnexError(where, str(e)) from None
    out = []
    for k, (start, stop) in enumerate(windows):
        eid = log.source_id if window_s is None else f"{log.source_id}-w{k:02d}"
        ts = log.timestamps_us[start:stop]
        g = log.ego_global[start:stop]
        origin = origin_of(g[:, 0], g[:, 1], g[:, 2], g[:, 3])
        frames, route = build_ego_frames(ts, g[:, 0], g[:, 1], g[:, 2], g[:, 3], origin, log.vehicle.wheelbase_m,
                                         load_rules().rollout)
        camera = _fill_camera(frames, _select_frames(log.camera, start, stop))
        lineage = dict(log.lineage)
        lineage["assembler"] = {"version": ASSEMBLER_VERSION, "mapless": True, "window_s": window_s,
                                "stride_s": stride_s, "log_frames": [int(start), int(stop)]}
        meta = EpisodeMeta(episode_id=eid, source=log.source, source_dataset=log.source_dataset,
                           source_id=log.source_id, log_id=log.log_id, location=log.location,
                           start_timestamp_us=int(ts[0]), origin=origin, vehicle=log.vehicle, split=log.split,
                           window_start_frame=int(start), tags=tuple(log.tags), scenario=window_scenario(log, ts),
                           source_files=tuple(log.source_files), camera=log.camera_calibration, lineage=lineage)
        tables = {"frames": frames, "route": route, "map": S.MAP.empty_table(), "bev": S.BEV.empty_table()}
        if camera is not None:
            tables["camera"] = pa.table({
                "frame_index": pa.array(camera["frame_index"].to_numpy(np.int32)),
                "timestamp_us": pa.array(camera["timestamp_us"].to_numpy(np.int64)),
                "source_file": pa.array(camera["source_file"].astype(str).tolist(), type=pa.string()),
                "jpeg": pa.array(camera["jpeg"].tolist(), type=pa.binary())}, schema=S.CAMERA)
        expl = _explanation_frames(log.explanations, ts)
        if expl is not None:
            tables["explanations"] = expl
        out.append(EpisodeData(meta=meta, tables=tables, region=None))
    return out


def _convert_clip(clip: ClipAnnotation, *, video: str, info: str, split: str, source_dataset: str,
                  tags_dir: str, out: str, command: str, window_s, stride_s) -> list[str]:
    tags = read_scenario_tags(Path(tags_dir), levels=0)
    log = clip_log(clip, Path(video), Path(info), split, source_dataset, tags)
    episodes = assemble_mapless(log, window_s, stride_s)
    return DatasetWriter(out, command).write_item(clip.record_id, episodes)


def _annotation_rows(ann: AnnotationFile, splits: dict[str, str], status: dict[str, tuple[str, str | None, list]]):
    rows = []
    for c in ann.clips:
        st, reason, eids = status[c.record_id]
        for a in c.actions:
            rows.append({"record_id": c.record_id, "video_id": c.video_id, "csv_line": c.line,
                         "split": splits.get(c.video_id, C.Split.UNASSIGNED.value), "status": st, "reason": reason,
                         "episode_ids": eids, "action_index": a.index, "start_s": a.start_s, "end_s": a.end_s,
                         "maneuver": maneuver_of(a.action), "action": a.action, "justification": a.justification})
    return pa.Table.from_pylist(rows, schema=ANNOTATIONS_SCHEMA)


def _write_annotations(root: Path, table: pa.Table) -> None:


    with AtomicFile(root / ANNOTATIONS_TABLE) as tmp:
        pq.write_table(table, tmp, compression="zstd")


@dataclass(frozen=True)
class BddxCounts:
    """The BDD-X part of a conversion summary: CSV ``rows`` (``empty_rows`` of them blank), the
    ``actions`` they hold, actions skipped for a defect ({defect kind: count}), and the clips that
    became episodes (``episode_records``) or annotation-only records."""

    rows: int
    empty_rows: int
    actions: int
    skipped_actions: dict[str, int]
    episode_records: int
    annotation_only: int

    def __post_init__(self) -> None:
        if set(self.skipped_actions) != set(DEFECT_KINDS):
            raise ValueError(f"BddxCounts.skipped_actions must count {', '.join(DEFECT_KINDS)}")

    def describe(self) -> str:
        d = self.skipped_actions
        return (f"{self.rows} CSV rows ({self.empty_rows} empty), {self.actions} actions; skipped actions: "
                f"{d['cells_empty']} with empty cells, {d['time_not_numeric']} with a non-numeric time, "
                f"{d['end_before_start']} ending before they start; {self.episode_records} clips as episodes, "
                f"{self.annotation_only} annotation-only")


def convert_bddx(inputs: Inputs, out: str | Path, workers: int = 1, window_s: float | None = None,
                 stride_s: float | None = None, executor: str = "local", address: str | None = None,
                 command: str = "convert bddx", quiet: bool = True, warn=None) -> ConversionSummary:
    """Convert the CSV's clips (the summary's items; its details: :class:`BddxCounts`). ``warn(line)`` gets
    one line per skipped action."""
    csv_path = Path(inputs.annotations).resolve()
    ann = read_annotations(csv_path)
    for d in ann.defects:
        if warn is not None:
            warn(f"{csv_path.name}: {d}: action skipped")
    splits = read_splits(Path(inputs.splits)) if inputs.splits else {}
    source_dataset = "bdd-x-synth" if is_synthetic(csv_path) else "bdd-x-v1"
    videos = Path(inputs.videos).resolve() if inputs.videos else None
    info_dir = Path(inputs.info).resolve() if inputs.info else None
    for p, opt in ((videos, "--videos"), (info_dir, "--info")):
        if p is not None and not p.is_dir():
            raise MdnexError(p, f"no such folder ({opt})")
    writer = DatasetWriter(out, command, params={"converter": SOURCE, "window_s": window_s, "stride_s": stride_s})

    status: dict[str, tuple[str, str | None, list]] = {}
    todo, plan = [], {}
    failed: dict[str, str] = {}
    skipped = 0
    with writer.exclusive():
        for c in ann.clips:
            if videos is None:
                status[c.record_id] = ("annotation_only", NO_VIDEOS, [])
                continue
            vp = find_video(videos, c.video_name, c.video_id)
            if vp is None:
                msg = f"{videos / (c.video_name or c.video_id)}: video not found (CSV line {c.line})"
                failed[c.record_id] = msg
                writer.record_failure(c.record_id, msg)
                status[c.record_id] = ("annotation_only", "video not found", [])
                continue
            ip = info_dir / f"{c.video_id}.json" if info_dir is not None else None
            if ip is None or not ip.is_file():
                status[c.record_id] = ("annotation_only", NO_INFO, [])
                continue
            if writer.is_done(c.record_id):
                skipped += 1
                status[c.record_id] = ("episode", None, list(writer._ledger(c.record_id)["episodes"]))
                continue
            todo.append(c)
            plan[c.record_id] = (str(vp), str(ip))

        work = functools.partial(_run_planned, plan=plan, splits=splits, source_dataset=source_dataset,
                                 tags_dir=str(csv_path.parent), out=str(out), command=command, window_s=window_s,
                                 stride_s=stride_s)
        converted, episodes, item_failed = run_and_record(writer, work, todo, item_id=lambda c: c.record_id,
                                                          workers=workers, executor=executor, address=address,
                                                          desc=None if quiet else "bddx", quiet=quiet)
        failed.update(item_failed)
        for c in todo:
            if c.record_id in item_failed:
                status[c.record_id] = ("annotation_only", "conversion failed", [])
            else:
                status[c.record_id] = ("episode", None, list(writer._ledger(c.record_id)["episodes"]))
        _write_annotations(writer.root, _annotation_rows(ann, splits, status))
        manifest = finalize_dataset(writer, extra={"bddx": {
            "annotation_rows": ann.rows, "empty_rows": ann.empty_rows, "clips": len(ann.clips),
            "annotation_only_records": sum(1 for s in status.values() if s[0] == "annotation_only"),
            "skipped_actions": ann.defect_counts()}})
    counts = BddxCounts(rows=ann.rows, empty_rows=ann.empty_rows, actions=ann.n_actions,
                        skipped_actions=ann.defect_counts(),
                        episode_records=sum(1 for s in status.values() if s[0] == "episode"),
                        annotation_only=sum(1 for s in status.values() if s[0] == "annotation_only"))
    return ConversionSummary("bddx", items=len(ann.clips), converted=converted, skipped=skipped, failed=failed,
                             episodes_written=episodes, manifest=manifest, details=counts)


def _run_planned(c: ClipAnnotation, *, plan, splits, source_dataset, tags_dir, out, command, window_s,
                 stride_s) -> list[str]:
    v, i = plan[c.record_id]
    return _convert_clip(c, video=v, info=i, split=splits.get(c.video_id, C.Split.UNASSIGNED.value),
                         source_dataset=source_dataset, tags_dir=tags_dir, out=out, command=command,
                         window_s=window_s, stride_s=stride_s)
