"""Waymo conversion driver: inputs -> work items -> episodes, resumable and fault-tolerant.

Work items (one ledger entry each): a WOMD Scenario or tf.Example record (``FILE@OFFSET``),
a perception segment file (all its ``Frame`` records) or a v2 Parquet segment
(``ROOT#SEGMENT``). A damaged file or record fails only its own item.
"""

from __future__ import annotations

import functools
import glob
import os
from dataclasses import dataclass
from pathlib import Path

from mdnex.errors import MdnexError
from mdnex.io import tfrecord
from mdnex.converters.waymo.wire import detect_record_type

TFRECORD_PATTERNS = ("*.tfrecord", "*.tfrecord-*", "*.tfrecord.gz", "*.tfrecords")


@dataclass(frozen=True)
class WorkItem:
    """One unit of conversion. ``kind``: scenario | tf_example | frame | v2 | bad."""

    item_id: str
    kind: str
    path: str
    offset: int = -1
    segment: str = ""
    error: str = ""


def _expand(inputs: list[str]) -> list[Path]:
    """Files and v2 roots named by paths or globs (directories are searched for TFRecords)."""
    from mdnex.converters.waymo.v2 import is_v2_root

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


def _is_gzip(path: str | Path) -> bool:
    with open(path, "rb") as f:
        return f.read(2) == b"\x1f\x8b"


def plan_items(inputs: list[str]) -> list[WorkItem]:
    """Work items of all inputs; an unreadable file becomes one ``bad`` item carrying its error."""
    from mdnex.converters.waymo.v2 import is_v2_root, v2_segments

    items: list[WorkItem] = []
    for p in _expand(inputs):
        if p.is_dir() and is_v2_root(p):
            items += [WorkItem(f"{p}#{seg}", "v2", str(p), segment=seg) for seg in v2_segments(p)]
            continue
        try:
            first = next(tfrecord.iter_records(p), None)
            if first is None:
                raise MdnexError(p, "empty TFRecord file (no records)")
            kind = detect_record_type(first[1])
            if kind is None:
                raise MdnexError(p, "record at byte offset 0: not a Scenario, Frame or tf.Example proto")
            if kind == "e2ed_frame":
                raise MdnexError(p, "end-to-end driving (E2ED) frames are not supported by this converter")
            if kind == "frame":
                items.append(WorkItem(str(p), "frame", str(p)))
            else:
                offsets = ([o for o, _ in tfrecord.iter_records(p, verify=False)] if _is_gzip(p)
                           else tfrecord.record_offsets(p))
                items += [WorkItem(f"{p}@{o}", kind, str(p), offset=o) for o in offsets]
        except MdnexError as e:
            items.append(WorkItem(str(p), "bad", str(p), error=e.what))
    return items


def _read_record(item: WorkItem) -> bytes:
    if _is_gzip(item.path):
        for off, payload in tfrecord.iter_records(item.path):
            if off == item.offset:
                return payload
        raise MdnexError(item.path, f"no record at byte offset {item.offset}")
    return tfrecord.read_record_at(item.path, item.offset)


def decode_item(item: WorkItem):
    """The :class:`WaymoLog` of one work item (raises MdnexError on bad input)."""
    if item.kind == "bad":
        raise MdnexError(item.path, item.error or "unreadable")
    if item.kind == "scenario":
        from mdnex.converters.waymo.scenario import parse_scenario, scenario_to_log

        where = f"{item.path}@{item.offset}"
        payload = _read_record(item)
        return scenario_to_log(parse_scenario(payload, where), where, item.path, payload)
    if item.kind == "tf_example":
        from mdnex.converters.waymo.tfexample import example_to_log, parse_example

        where = f"{item.path}@{item.offset}"
        return example_to_log(parse_example(_read_record(item), where), where, item.path)
    if item.kind == "frame":
        from mdnex.converters.waymo.perception import segment_to_log

        return segment_to_log(item.path)
    if item.kind == "v2":
        from mdnex.converters.waymo.v2 import v2_segment_to_log

        return v2_segment_to_log(Path(item.path), item.segment)
    raise MdnexError(item.item_id, f"unknown work item kind {item.kind!r}")


def convert_item(item: WorkItem, out_dir: str, command: str, window_s: float | None,
                 stride_s: float | None) -> list[str]:
    """Decode, assemble and write one work item; returns the written episode ids."""
    from mdnex.converters.assemble import assemble_episodes
    from mdnex.converters.waymo.log import to_source_log
    from mdnex.io.writer import DatasetWriter

    from mdnex.converters.common import (explanations_for, is_synthetic, portable_source_paths, read_explanations,
                                         read_scenario_tags)

    log = decode_item(item)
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
    from mdnex.converters.common import add_render_reference, read_render_references  # synth.json render block
    add_render_reference(source_log.lineage, read_render_references(Path(item.path).parent), source_log.source_id)
    episodes = assemble_episodes(source_log, window_s=window_s, stride_s=stride_s)
    return DatasetWriter(out_dir, command).write_item(item.item_id, episodes)


def convert_waymo(inputs: list[str], out_dir: str | os.PathLike, workers: int = 1, window_s: float | None = None,
                  stride_s: float | None = None, executor: str = "local", address: str | None = None,
                  quiet: bool = True, command: str = "mdnex convert waymo") -> dict:
    """Convert Waymo inputs into the dataset at ``out_dir`` (create or resume).

    Returns a summary: items, converted, skipped (already done), episodes, failed {item: message},
    and the manifest.
    """
    from mdnex.converters.common import run_and_record
    from mdnex.io.writer import DatasetWriter

    writer = DatasetWriter(out_dir, command, params={"converter": "waymo", "window_s": window_s, "stride_s": stride_s})
    items = plan_items(inputs)
    with writer.exclusive():
        # A file that failed as a whole before and now splits into records is resolved at file level.
        stale = writer.failures()
        for path in {it.path for it in items if it.kind in ("scenario", "tf_example") and it.path in stale}:
            writer.write_item(path, [])
        todo = [it for it in items if not writer.is_done(it.item_id)]
        fn = functools.partial(convert_item, out_dir=str(out_dir), command=command, window_s=window_s,
                               stride_s=stride_s)
        converted, n_eps, failed = run_and_record(writer, fn, todo, item_id=lambda it: it.item_id, workers=workers,
                                                  executor=executor, address=address,
                                                  desc=None if quiet else "waymo", quiet=quiet)
        manifest = writer.finalize()
    return {"items": len(items), "converted": converted, "skipped": len(items) - len(todo),
            "episodes_written": n_eps, "failed": failed, "manifest": manifest}
