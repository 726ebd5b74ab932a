"""Resumable pipeline stages, each run in a fresh child process, with wall time and peak memory.

A stage is a library call: a Python function (``"module:function"``) with JSON keyword
arguments, typically a configuration's fields. Each runs in its own child process so
its peak resident memory is its own: the child reports the larger of its VmHWM and its
largest waited descendant's maxrss. A finished stage writes ``OUT/.stages/<name>.json`` atomically; a rerun
skips the stage when the marker's key (its arguments plus the keys of the stages it
depends on) is unchanged and its outputs still exist.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from mdnex.errors import MdnexError
from mdnex.io.atomic import write_json_atomic
from mdnex.lifetime import die_with_parent

MARKERS = ".stages"
STAGES_JSON = "stages.json"


@dataclass(frozen=True)
class Stage:
    """One pipeline step: ``func`` (``"module:function"``) called with ``kwargs`` in a child process."""

    name: str
    func: str
    kwargs: dict = field(default_factory=dict)
    outputs: tuple[str, ...] = ()
    after: tuple[str, ...] = ()
    partial_ok: tuple[str, ...] = ()
    """Paths whose presence makes a non-zero exit a partial success (e.g. a converter that wrote
    a dataset but failed some inputs): the stage counts as done, with the error as a warning."""

    def __post_init__(self) -> None:
        if ":" not in self.func:
            raise ValueError(f"stage {self.name}: func must be 'module:function'")

    def command(self) -> list[str]:
        return [sys.executable, "-m", "mdnex.leaderboard.stages", self.func, json.dumps(self.kwargs, sort_keys=True)]

    def key(self, upstream: dict[str, str]) -> str:
        h = hashlib.sha256(json.dumps([self.func, self.kwargs, self.outputs], sort_keys=True,
                                      default=str).encode())
        for dep in self.after:
            h.update(f"{dep}={upstream.get(dep, '')}".encode())
        return h.hexdigest()[:16]


@dataclass(frozen=True)
class StageRecord:
    name: str
    status: str            # done | reused | failed
    wall_s: float
    peak_rss_mb: float
    key: str
    command: str
    error: str = ""
    warning: str = ""

    def __post_init__(self) -> None:
        if self.status not in ("done", "reused", "failed"):
            raise ValueError(f"bad stage status {self.status!r}")


RSS_ENV = "MDNEX_STAGE_RSS_FILE"
"""The child writes its own peak memory here (see :func:`_record_peak`)."""
PARENT_ENV = "MDNEX_STAGE_PARENT_PID"
"""The runner's pid: a stage child ends when the runner does (:func:`mdnex.lifetime.die_with_parent`)."""


def _peak_rss_mb() -> float:
    """Peak RSS of this process since its exec (VmHWM) or of its largest waited child [MB].

    The parent's ``wait4`` figure is not used alone: at exec Linux folds the *parent's* resident
    size into the child's maxrss, so every stage would read at least the size of the runner.
    """
    import resource

    hwm_kb = 0.0
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    hwm_kb = float(line.split()[1])
    except OSError:
        hwm_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return max(hwm_kb, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss) / 1024.0


def _record_peak() -> None:
    path = os.environ.get(RSS_ENV)
    if path:
        Path(path).write_text(f"{_peak_rss_mb():.3f}\n")


def _run_child(cmd: list[str], quiet: bool, env: dict | None) -> tuple[int, float, float, str]:
    """Run, return (exit code, wall s, peak RSS MB, the tail of its stderr).

    stderr is always captured (for the one-line error) and, unless quiet, copied through
    live so progress bars show; stdout is passed through unless quiet.
    """
    import tempfile
    import threading

    fd, rss_file = tempfile.mkstemp(prefix=".tmp-rss-")
    os.close(fd)
    env = {**(os.environ if env is None else env), RSS_ENV: rss_file, PARENT_ENV: str(os.getpid())}
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL if quiet else None, stderr=subprocess.PIPE, env=env)
    tail = bytearray()

    def tee() -> None:
        fd = p.stderr.fileno()
        while chunk := os.read(fd, 4096):
            if not quiet:
                sys.stderr.buffer.write(chunk)
                sys.stderr.buffer.flush()
            tail.extend(chunk)
            del tail[:-8192]

    th = threading.Thread(target=tee, daemon=True)
    th.start()
    _, status, ru = os.wait4(p.pid, 0)  # rusage of this child and its descendants
    th.join()
    p.stderr.close()
    p.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    try:
        rss = float(Path(rss_file).read_text())
    except (OSError, ValueError):  # the child died before recording: the coarse wait4 figure
        rss = ru.ru_maxrss / 1024.0
    finally:
        Path(rss_file).unlink(missing_ok=True)
    return p.returncode, wall, rss, tail.decode(errors="replace")


def _usable(path: Path) -> bool:
    """A partial output counts only if it exists and, for a dataset manifest, holds episodes."""
    if not path.exists():
        return False
    if path.name == "mdnex.json":
        try:
            return int(json.loads(path.read_text()).get("counts", {}).get("episodes", 0)) > 0
        except (OSError, ValueError, TypeError, AttributeError):
            return False
    return True


def _last_error(text: str) -> str:
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    errs = [ln for ln in lines if ln.startswith("error:")]
    return (errs[-1] if errs else (lines[-1] if lines else "")).removeprefix("error: ")


def run_pipeline(stages: list[Stage], out: Path, quiet: bool = False, echo=print,
                 env: dict | None = None, jobs: int = 1) -> list[StageRecord]:
    """Run stages, reusing finished ones; up to ``jobs`` stages whose ``after`` stages are
    finished run at once. The first failure stops new starts and raises MdnexError once the
    running stages have ended. Records (and ``stages.json``) keep the stage list's order."""
    import queue
    import threading

    out = Path(out)
    (out / MARKERS).mkdir(parents=True, exist_ok=True)
    names = [st.name for st in stages]
    if len(set(names)) != len(names):
        raise ValueError("run_pipeline: stage names must be unique")
    for st in stages:
        missing = [d for d in st.after if d not in names[: names.index(st.name)]]
        if missing:
            raise ValueError(f"stage {st.name}: depends on {missing}, which do not come before it")
    keys: dict[str, str] = {}
    recs: dict[str, StageRecord] = {}
    total = len(stages)
    index = {st.name: i for i, st in enumerate(stages, 1)}
    pending = list(stages)
    running: dict[str, tuple[Stage, str, str]] = {}
    done_q: queue.Queue = queue.Queue()
    failure: MdnexError | None = None

    def ordered() -> list[StageRecord]:
        return [recs[n] for n in names if n in recs]

    def launch(st: Stage, key: str) -> None:
        cmd_text = f"{st.func}({json.dumps(st.kwargs)})"
        running[st.name] = (st, key, cmd_text)
        echo(f"[{index[st.name]}/{total}] {st.name}: running")
        threading.Thread(target=lambda: done_q.put((st.name, _run_child(st.command(), quiet, env))),
                         daemon=True).start()

    def finish(name: str, result) -> None:
        nonlocal failure
        st, key, cmd_text = running.pop(name)
        rc, wall, rss, text = result
        tag = f"[{index[name]}/{total}] {name}"
        warning = ""
        if rc != 0 and st.partial_ok and all(_usable(out / p) for p in st.partial_ok):
            warning = _last_error(text) or f"exit code {rc}"
            echo(f"{tag}: partial: {warning}")
            rc = 0
        if rc != 0:
            err = _last_error(text)
            recs[name] = StageRecord(name, "failed", wall, rss, key, cmd_text, err)
            echo(f"{tag}: failed after {wall:.1f} s")
            if failure is None:
                failure = MdnexError(f"stage {name}", f"failed after {wall:.1f} s: {err or f'exit code {rc}'}")
            return
        run_id = f"{key}-{time.time_ns()}"
        keys[name] = run_id
        write_json_atomic(out / MARKERS / f"{name}.json",
                          {"name": name, "status": "done", "key": key, "run_id": run_id, "wall_s": wall,
                           "peak_rss_mb": rss, "command": cmd_text, "warning": warning})
        recs[name] = StageRecord(name, "done", wall, rss, key, cmd_text, warning=warning)
        echo(f"{tag}: done in {wall:.1f} s, peak {rss:.0f} MB")

    try:
        while pending or running:
            started = True
            while started and failure is None:
                started = False
                for st in list(pending):
                    if not all(d in keys for d in st.after):
                        continue  # waits on a stage that has not finished
                    key = st.key(keys)
                    marker = out / MARKERS / f"{st.name}.json"
                    prev = json.loads(marker.read_text()) if marker.exists() else None
                    if (prev and prev.get("key") == key and prev.get("status") == "done"
                            and all((out / o).exists() for o in st.outputs)):
                        pending.remove(st)
                        keys[st.name] = prev["run_id"]
                        recs[st.name] = StageRecord(st.name, "reused", float(prev["wall_s"]),
                                                    float(prev["peak_rss_mb"]), key, prev.get("command", ""),
                                                    warning=prev.get("warning", ""))
                        echo(f"[{index[st.name]}/{total}] {st.name}: reused (finished earlier in "
                             f"{recs[st.name].wall_s:.1f} s)")
                        started = True
                    elif len(running) < max(1, jobs):
                        pending.remove(st)
                        marker.unlink(missing_ok=True)
                        launch(st, key)
                        started = True
                    else:
                        break  # keep the list order: later stages wait for a free slot
            write_stages_json(out, ordered())
            if not running:
                if failure is not None or not pending:
                    break
                stuck = ", ".join(st.name for st in pending)
                raise MdnexError("pipeline", f"stages wait on stages that did not finish: {stuck}")
            name, result = done_q.get()
            finish(name, result)
            write_stages_json(out, ordered())
    finally:
        write_stages_json(out, ordered())
    if failure is not None:
        raise failure
    return ordered()


def write_stages_json(out: Path, records: list[StageRecord]) -> None:
    write_json_atomic(Path(out) / STAGES_JSON, {
        "stages": [vars(r) for r in records],
        "total_wall_s": sum(r.wall_s for r in records if r.status != "reused"),
        "total_wall_s_all_stages": sum(r.wall_s for r in records),
        "peak_rss_mb": max((r.peak_rss_mb for r in records), default=0.0),
    })


def _main(argv: list[str]) -> int:
    """Child entry point: ``mod:fn '{json}'`` calls the stage function with those keyword arguments."""
    import atexit

    if os.environ.get(PARENT_ENV):
        # a killed runner takes its stages with it, so nothing writes into OUT after the job is gone
        # (the stage's own workers and sandboxes die with the stage in turn)
        die_with_parent(int(os.environ[PARENT_ENV]))
    atexit.register(_record_peak)
    mod, fn = argv[0].split(":")
    kwargs = json.loads(argv[1]) if len(argv) > 1 else {}
    try:
        getattr(importlib.import_module(mod), fn)(**kwargs)
    except MdnexError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
