"""``convert_nuscenes``: every selected scene of a nuScenes version into an MD-NEX dataset.

Work item = one scene. Each worker process builds the table index once (only the scenes
still to do) and a map cache per location, converts its scenes and writes them through
its own :class:`DatasetWriter` (atomic per episode, ledger per scene). A broken scene
becomes a one-line ledger failure; a rerun converts only failed or missing scenes.
"""

from __future__ import annotations

import functools
from pathlib import Path

from mdnex.converters.assemble import assemble_episodes
from mdnex.converters.common import (
    add_render_reference,
    explanations_for,
    finalize_dataset,
    read_explanations,
    read_render_references,
    read_scenario_tags,
    run_and_record,
)
from mdnex.converters.nuscenes.jsonstream import iter_records
from mdnex.converters.nuscenes.scene import scene_log
from mdnex.converters.nuscenes.tables import VERSIONS, NuScenesIndex
from mdnex.converters.summary import ConversionSummary
from mdnex.errors import MdnexError
from mdnex.io.writer import DatasetWriter

_WORKER: dict = {}


def _state(dataroot: str, version: str, scenes: tuple[str, ...]) -> dict:
    key = (dataroot, version, scenes)
    if _WORKER.get("key") != key:
        _WORKER.clear()
        _WORKER.update(key=key, index=NuScenesIndex(dataroot, version, list(scenes)), maps={},
                       explanations=read_explanations(Path(dataroot), levels=1),
                       render_refs=read_render_references(Path(dataroot), levels=1),
                       scenario_tags=read_scenario_tags(Path(dataroot), levels=1))
    return _WORKER


def _convert_scene(name: str, *, dataroot: str, version: str, scenes: tuple[str, ...], out: str, command: str,
                   window_s: float | None, stride_s: float | None) -> list[str]:
    st = _state(dataroot, version, scenes)
    log = scene_log(st["index"], name, st["maps"], st["explanations"])
    add_render_reference(log.lineage, st["render_refs"], name)
    log.scenario_tags = explanations_for(st["scenario_tags"], name)
    log.scenario_labelled = st["scenario_tags"] is not None
    episodes = assemble_episodes(log, window_s=window_s, stride_s=stride_s)
    return DatasetWriter(out, command).write_item(name, episodes)


def scene_names(dataroot: str | Path, version: str) -> list[str]:
    """Scene names of a version, in table order (reads only ``scene.json``)."""
    p = Path(dataroot) / version / "scene.json"
    if not p.exists():
        raise MdnexError(p, "missing nuScenes table (check --dataroot and --version)")
    return [str(r.get("name")) for r in iter_records(p)]


def convert_nuscenes(dataroot: str | Path, version: str, out: str | Path, scenes: list[str] | None = None,
                     workers: int = 1, window_s: float | None = None, stride_s: float | None = None,
                     executor: str = "local", address: str | None = None, command: str = "convert nuscenes",
                     quiet: bool = True, finalize: bool = True) -> ConversionSummary:
    """Convert scenes (the summary's items; failures by scene name).

    ``finalize=False`` leaves ``episodes.parquet`` / ``mdnex.json`` for a later
    ``finalize_dataset`` (manifest None).
    """
    if version not in VERSIONS:
        raise MdnexError("--version", f"unknown nuScenes version {version!r}; choose one of {', '.join(VERSIONS)}")
    dataroot = str(Path(dataroot).resolve())
    if not Path(dataroot).is_dir():
        raise MdnexError(dataroot, "no such dataroot folder")
    names = scene_names(dataroot, version)
    if scenes:
        unknown = sorted(set(scenes) - set(names))
        if unknown:
            raise MdnexError(Path(dataroot) / version / "scene.json", f"unknown scenes {', '.join(unknown[:5])}")
        names = [n for n in names if n in set(scenes)]
    writer = DatasetWriter(out, command, params={"converter": "nuscenes", "version": version, "window_s": window_s,
                                                 "stride_s": stride_s})
    with writer.exclusive():
        todo = [n for n in names if not writer.is_done(n)]
        fn = functools.partial(_convert_scene, dataroot=dataroot, version=version, scenes=tuple(todo), out=str(out),
                               command=command, window_s=window_s, stride_s=stride_s)
        _, episodes, failed = run_and_record(writer, fn, todo, workers=workers, executor=executor, address=address,
                                             desc=None if quiet else "nuscenes", quiet=quiet)
        manifest = finalize_dataset(writer) if finalize else None
    return ConversionSummary(f"nuscenes {version}", items=len(names), converted=len(todo) - len(failed),
                             skipped=len(names) - len(todo), failed=failed, episodes_written=episodes,
                             manifest=manifest)
