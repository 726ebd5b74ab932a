"""Waymo conversion driver: inputs -> work items -> episodes, resumable and fault-tolerant.

Work items (one ledger entry each): a WOMD Scenario or tf.Example record (``FILE@OFFSET``),
a perception segment file (all its ``Frame`` records) or a v2 Parquet segment
(``ROOT#SEGMENT``). A damaged file or record fails only its own item: the records before a
damaged stretch of a TFRecord file still convert and the stretch is its own failed ledger entry
``FILE@OFFSET`` (offset of the bad record); with ``resync`` the records after it convert too.
"""

from __future__ import annotations

import dataclasses
import functools
import glob
import os
from dataclasses import dataclass
from pathlib import Path

from mdnex.converters.assemble import assemble_episodes
from mdnex.converters.common import (
    add_render_reference,
    explanations_for,
    finalize_dataset,
    is_synthetic,
    portable_source_paths,
    read_explanations,
    read_render_references,
    read_scenario_tags,
    run_and_record,
)
from mdnex.converters.summary import ConversionSummary
from mdnex.converters.waymo.log import to_source_log
from mdnex.converters.waymo.perception import TRUNCATED_TAG, segment_to_log
from mdnex.converters.waymo.scenario import parse_scenario, scenario_to_log
from mdnex.converters.waymo.tfexample import example_to_log, parse_example
from mdnex.converters.waymo.v2 import is_v2_root, v2_segment_to_log, v2_segments
from mdnex.converters.waymo.wire import detect_record_type
from mdnex.errors import MdnexError
from mdnex.io import tfrecord
from mdnex.io.writer import DatasetWriter

TFRECORD_PATTERNS = ("*.tfrecord", "*.tfrecord-*", "*.tfrecord.gz", "*.tfrecords")
RECORD_KINDS = ("scenario", "tf_example")
"""Work item kinds that are one TFRecord record each."""


@dataclass(frozen=True)
class WorkItem:
    """One unit of conversion. ``kind``: scenario | tf_example | frame | v2 | bad."""

    item_id: str
    kind: str
    path: str
    offset: int = -1
    segment: str = ""
    error: str = ""
    stale_damage: tuple[str, ...] = ()
    """Frame segments: ``FILE@OFFSET`` damage entries an earlier run recorded (resolved when gone)."""


def _expand(inputs: list[str]) -> list[Path]:
    """Files and v2 roots named by paths or globs (directories are searched for TFRecords)."""
    out: list[Path] = []
    for pattern in inputs:
        matches = sorted(glob.glob(os.path.expanduser(pattern))) if glob.has_magic(pattern) else [pattern]
        if not matches:
            raise MdnexError(pattern, "no input matches this path or pattern")
        for m in matches:
            p = Path(m)
            if p.is_dir() and not is_v2_root(p):
                found = sorted({f for pat in TFRECORD_PATTERNS for f in p.rglob(pat) if f.is_file()})
                found += sorted({d.parent for d in p.rglob("vehicle_pose") if is_v2_root(d.parent)})
                if not found:
                    raise MdnexError(p, "folder holds no TFRecord files and no v2 Parquet components")
                out += found
            elif p.exists():
                out.append(p)
            else:
                raise MdnexError(p, "input not found")
    seen, uniq = set(), []
    for p in out:
        key = str(p.resolve())
        if key not in seen:
            seen.add(key)
            uniq.append(p.resolve())
    return uniq


def record_file(item_id: str) -> str:
    """The file a ``FILE`` or ``FILE@OFFSET`` item id names (other ids are returned as they are)."""
    head, sep, tail = item_id.rpartition("@")
    return head if sep and tail.isdigit() else item_id


def _plan_file(p: Path, resync: bool) -> list[WorkItem]:
    """Work items of one TFRecord file; a damaged stretch becomes a ``bad`` item ``FILE@OFFSET``.

    The file's kind comes from its first valid record. Records are located by their CRC-checked
    length fields; a broken chain (damaged length, truncation) ends the file there unless ``resync``.
    """
    skipped: list[tfrecord.TFRecordDamage] = []
    first = next(tfrecord.iter_records(p, resync=resync, skipped=skipped), None)
    if first is None:
        raise skipped[0] if skipped else MdnexError(p, "empty TFRecord file (no records)")
    kind = detect_record_type(first[1])
    if kind is None:
        raise MdnexError(p, f"record at byte offset {first[0]}: not a Scenario, Frame or tf.Example proto")
    if kind == "e2ed_frame":
        raise MdnexError(p, "end-to-end driving (E2ED) frames are not supported by this converter")
    if kind == "frame":
        return [WorkItem(str(p), "frame", str(p))]
    offsets: list[int] = []
    damage: list[tfrecord.TFRecordDamage] = []
    try:
        for o in tfrecord.iter_offsets(p, resync=resync, skipped=damage):
            offsets.append(o)
    except tfrecord.TFRecordDamage as e:
        damage.append(e)
    return ([WorkItem(f"{p}@{o}", kind, str(p), offset=o) for o in offsets]
            + [WorkItem(f"{p}@{d.offset}", "bad", str(p), offset=d.offset, error=d.what) for d in damage])


def plan_items(inputs: list[str], resync: bool = False) -> list[WorkItem]:
    """Work items of all inputs; an unreadable file becomes one ``bad`` item carrying its error."""
    items: list[WorkItem] = []
    for p in _expand(inputs):
        if p.is_dir() and is_v2_root(p):
            items += [WorkItem(f"{p}#{seg}", "v2", str(p), segment=seg) for seg in v2_segments(p)]
            continue
        try:
            items += _plan_file(p, resync)
        except MdnexError as e:
            items.append(WorkItem(str(p), "bad", str(p), error=e.what))
    return items


def decode_item(item: WorkItem, resync: bool = False):
    """The :class:`WaymoLog` of one work item (raises MdnexError on bad input); ``resync``: a
    perception segment goes on reading after a damaged stretch."""
    if item.kind == "bad":
        raise MdnexError(item.path, item.error or "unreadable")
    if item.kind == "scenario":

        where = f"{item.path}@{item.offset}"
        payload = tfrecord.read_record_at(item.path, item.offset)
        return scenario_to_log(parse_scenario(payload, where), where, item.path, payload)
    if item.kind == "tf_example":

        where = f"{item.path}@{item.offset}"
        return example_to_log(parse_example(tfrecord.read_record_at(item.path, item.offset), where), where, item.path)
    if item.kind == "frame":

        return segment_to_log(item.path, resync)
    if item.kind == "v2":

        return v2_segment_to_log(Path(item.path), item.segment)
    raise MdnexError(item.item_id, f"unknown work item kind {item.kind!r}")


def _record_segment_damage(writer, item: WorkItem, log) -> set[str]:
    """Ledger failures ``FILE@OFFSET`` for the damaged stretches of a converted segment; returns their keys."""
    ts = log.timestamps_us
    kept = f"converted the {len(ts)} frames ({(ts[-1] - ts[0]) * 1e-6:.1f} s) kept, tagged {TRUNCATED_TAG}"
    keys = set()
    for d in log.source_damage:
        key = f"{item.path}@{d.offset}"
        writer.record_failure(key, f"{d}; {kept}")
        keys.add(key)
    return keys


def convert_item(item: WorkItem, out_dir: str, command: str, window_s: float | None,
                 stride_s: float | None, resync: bool = False) -> list[str]:
    """Decode, assemble and write one work item; returns the written episode ids.

    A damaged perception segment that still gives episodes writes them and records each damaged
    stretch as its own failed ledger entry ``FILE@OFFSET``; one that gives none fails as a whole.
    """


    log = decode_item(item, resync)
    try:
        source_log = to_source_log(log)
    except ValueError as e:
        raise MdnexError(item.item_id, str(e)) from None
    # explanations.jsonl beside the records (or one or two folders up), keyed by scenario/segment id
    expl = explanations_for(read_explanations(Path(item.path).parent), source_log.source_id)
    if expl is not None:
        source_log.explanations = expl
    tags = read_scenario_tags(Path(item.path).parent)
    source_log.scenario_tags = explanations_for(tags, source_log.source_id)
    source_log.scenario_labelled = tags is not None
    source_log.source_files = portable_source_paths(source_log.source_files)
    if source_log.camera is not None and len(source_log.camera):
        source_log.camera["source_file"] = [portable_source_paths((f,))[0] if f else f
                                            for f in source_log.camera["source_file"].astype(str)]
    if is_synthetic(item.path):
        source_log.tags = tuple(sorted(set(source_log.tags) | {"synthetic"}))
    add_render_reference(source_log.lineage, read_render_references(Path(item.path).parent), source_log.source_id)
    episodes = assemble_episodes(source_log, window_s=window_s, stride_s=stride_s)
    writer = DatasetWriter(out_dir, command)
    found: set[str] = set()
    if log.source_damage:
        if not episodes:
            span_s = (log.timestamps_us[-1] - log.timestamps_us[0]) * 1e-6
            raise MdnexError(item.path, f"{'; '.join(d.what for d in log.source_damage)}; the {span_s:.1f} s of "
                                        f"intact frames hold no {window_s:g} s window: segment not converted")
        found = _record_segment_damage(writer, item, log)  # before the segment is done: a crash leaves it to redo
    ids = writer.write_item(item.item_id, episodes)
    for key in set(item.stale_damage) - found:
        writer.write_item(key, [])
    return ids


def convert_waymo(inputs: list[str], out_dir: str | os.PathLike, workers: int = 1, window_s: float | None = None,
                  stride_s: float | None = None, executor: str = "local", address: str | None = None,
                  quiet: bool = True, command: str = "mdnex convert waymo", resync: bool = False) -> ConversionSummary:
    """Convert Waymo inputs into the dataset at ``out_dir`` (create or resume).

    ``resync``: after a damaged stretch of a TFRecord file, go on at the next valid record (each
    skipped stretch is a failed ledger entry) instead of ending the file there.
    """

    writer = DatasetWriter(out_dir, command, params={"converter": "waymo", "window_s": window_s, "stride_s": stride_s})
    items = plan_items(inputs, resync)
    with writer.exclusive():
        stale = writer.failures()
        planned = {it.item_id for it in items}
        # Failures of a file planned record by record that this plan no longer has: the file failed
        # as a whole before and now splits into records, or a damaged stretch was repaired.
        record_files = {it.path for it in items if it.kind in RECORD_KINDS}
        for key in stale:
            if key not in planned and record_file(key) in record_files:
                writer.write_item(key, [])
        # A segment with recorded damage is read again (the file may have been repaired).
        damage_of: dict[str, list[str]] = {}
        for key in stale:
            if record_file(key) != key:
                damage_of.setdefault(record_file(key), []).append(key)
        items = [dataclasses.replace(it, stale_damage=tuple(damage_of.get(it.path, ()))) if it.kind == "frame" else it
                 for it in items]
        todo = [it for it in items if it.stale_damage or not writer.is_done(it.item_id)]
        fn = functools.partial(convert_item, out_dir=str(out_dir), command=command, window_s=window_s,
                               stride_s=stride_s, resync=resync)
        converted, n_eps, failed = run_and_record(writer, fn, todo, item_id=lambda it: it.item_id, workers=workers,
                                                  executor=executor, address=address,
                                                  desc=None if quiet else "waymo", quiet=quiet)
        # A segment that failed as a whole names its damage in its own message; one that converted
        # has each damaged stretch as a failure of its own, recorded by its worker.
        for it in todo:
            if it.item_id in failed:
                for key in it.stale_damage:
                    writer.write_item(key, [])
        segments = {it.path for it in todo if it.kind == "frame" and it.item_id not in failed}
        found = {key: msg for key, msg in writer.failures().items()
                 if record_file(key) != key and record_file(key) in segments}
        failed.update(found)
        manifest = finalize_dataset(writer)
    return ConversionSummary("waymo", items=len(items) + len(found), converted=converted,
                             skipped=len(items) - len(todo), failed=failed, episodes_written=n_eps,
                             manifest=manifest)
