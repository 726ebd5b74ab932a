"""One executor abstraction for converters and the evaluator.

``run_items(fn, items)`` runs ``fn(item)`` for every work item (a scene, a file, a group
of episodes) in-process (``workers=1``), in a local pool of worker processes, or on a Ray
cluster (``executor="ray"``, the ``ray`` extra). Results come back as
``(item, result_or_exception)`` in completion order; an exception raised by ``fn`` comes
back as that exception object.

The local pool is mdnex's own (not ``ProcessPoolExecutor``), so that:

* a lost worker costs only its item: each worker holds one item at a time, the parent
  knows which, and a worker that dies (any signal or exit) turns just that item into a
  :class:`WorkerDied` (``worker process died (signal SIGKILL) while running scene-0003``);
  a replacement worker is started and the other items go on. Work functions write their
  results atomically themselves, so the lost item leaves nothing half-written;
* workers never outlive the parent: each calls :func:`mdnex.lifetime.die_with_parent`
  first, so after a ``kill -9`` of the parent they end within about a second and write
  nothing more; when the consumer stops early (exception, Ctrl-C, generator closed) the
  parent terminates and joins them;
* workers are non-daemonic processes, so a work function may start a child process of its
  own (the evaluator's model sandbox).
"""

from __future__ import annotations

import dataclasses
import gc
import multiprocessing
import os
import pickle
import reprlib
import signal
import sys
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from multiprocessing.connection import Connection, wait
from multiprocessing.context import BaseContext
from typing import Any

from mdnex.errors import MdnexError
from mdnex.lifetime import die_with_parent

EXECUTORS = ("local", "ray")

# fork, as ProcessPoolExecutor used on Linux until now: workers start in milliseconds and
# inherit the parent's imports and state, so work functions defined in ``__main__`` or a
# ``python -c`` script keep working and the converters behave as before. It is safe here
# because the parent side of this pool runs no threads of its own (no feeder or manager
# thread whose locks a fork could copy half-held). Python 3.14 changes Linux's default to
# forkserver, hence the explicit choice. macOS (where fork is unsafe with system
# frameworks) and Windows (no fork) use spawn: work functions must then be importable.
START_METHOD = "fork" if sys.platform.startswith("linux") else "spawn"

STOP_GRACE_S = 2.0
"""How long [s] a stopped or terminated worker may take to exit before it is killed."""
ITEM_DESC_MAX = 120
"""Longest item description [characters] in a :class:`WorkerDied` message."""
_STOP = b""  # message that ends a worker's loop; pickle never produces empty bytes
_PICKLE = pickle.HIGHEST_PROTOCOL


class WorkerDied(RuntimeError):
    """A pool worker process ended (signal or exit) while it held an item; only that item is lost."""

    def __init__(self, description: str, exitcode: int):
        super().__init__(description, exitcode)  # both in args, so the error pickles
        self.description = description
        self.exitcode = exitcode

    def __str__(self) -> str:
        if self.exitcode < 0:
            try:
                how = f"signal {signal.Signals(-self.exitcode).name}"
            except ValueError:
                how = f"signal {-self.exitcode}"
        else:
            how = f"exit code {self.exitcode}"
        return f"worker process died ({how}) while running {self.description}"


class _ItemRepr(reprlib.Repr):
    """``reprlib`` with dataclasses shown field by field (work items are often dataclasses)."""

    def repr_instance(self, x: Any, level: int) -> str:
        if dataclasses.is_dataclass(x) and not isinstance(x, type):
            if level <= 0:
                return f"{type(x).__name__}(...)"
            fields = (f"{f.name}={self.repr1(getattr(x, f.name), level - 1)}" for f in dataclasses.fields(x) if f.repr)
            return f"{type(x).__name__}({', '.join(fields)})"
        return super().repr_instance(x, level)


_item_repr = _ItemRepr()
_item_repr.maxlevel, _item_repr.maxstring, _item_repr.maxother, _item_repr.maxtuple = 2, 48, 48, 4


def describe_item(item: Any) -> str:
    """A short one-line description of a work item: a name or path as is (its tail if long), else a short repr."""
    if isinstance(item, (str, os.PathLike)):
        text = " ".join(os.fspath(item).split())
        return text if len(text) <= ITEM_DESC_MAX else "..." + text[-(ITEM_DESC_MAX - 3):]  # a path's tail names it
    text = _item_repr.repr(item)
    return text if len(text) <= ITEM_DESC_MAX else text[: ITEM_DESC_MAX - 3] + "..."


def _progress(total: int, desc: str | None, quiet: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=quiet or desc is None, unit="item", leave=False)


def run_items(fn: Callable[[Any], Any], items: Iterable[Any], workers: int = 1, executor: str = "local",
              address: str | None = None, desc: str | None = None, quiet: bool = False,
              describe: Callable[[Any], str] = describe_item) -> Iterator[tuple[Any, Any]]:
    """Yield ``(item, fn(item))``, or ``(item, exception)`` when ``fn`` raised or its worker died.

    ``describe(item)`` names an item in the message of a :class:`WorkerDied` (local pool only).
    """
    items = list(items)
    if executor not in EXECUTORS:
        raise MdnexError("--executor", f"unknown executor {executor!r}; choose one of {', '.join(EXECUTORS)}")
    if workers < 1:
        raise MdnexError("--workers", f"must be >= 1, got {workers}")
    bar = _progress(len(items), desc, quiet)
    try:
        if executor == "ray":
            yield from _run_ray(fn, items, workers, address, bar)
        elif workers == 1 or len(items) <= 1:
            for item in items:
                try:
                    result = fn(item)
                except Exception as e:  # contained per item; the caller records it
                    result = e
                bar.update(1)
                yield item, result
        else:
            for item, result in _run_pool(fn, items, min(workers, len(items)), describe):
                bar.update(1)
                yield item, result
    finally:
        bar.close()


def _worker_main(fn: Callable[[Any], Any], conn: Connection, parent_pid: int) -> None:
    """A worker's life: run the items the parent sends, one at a time, until told to stop."""
    die_with_parent(parent_pid)  # the parent's pid from the parent: no race with its death during the fork
    # Ctrl-C reaches the whole process group; the parent decides what happens and stops us,
    # which spares a traceback per worker.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    while True:
        try:
            data = conn.recv_bytes()
        except EOFError:
            return
        if data == _STOP:
            return
        try:
            result = fn(pickle.loads(data))
        except Exception as e:  # contained per item, as in-process; anything harsher ends the worker
            result = e
        try:
            payload = pickle.dumps(result, _PICKLE)
        except Exception as e:
            payload = pickle.dumps(RuntimeError(f"the result could not be pickled: {type(e).__name__}: {e}"), _PICKLE)
        conn.send_bytes(payload)


class _Worker:
    """One worker process, its end of the pipe, and the item it holds."""

    def __init__(self, ctx: BaseContext, fn: Callable[[Any], Any]):
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_worker_main, args=(fn, child, os.getpid()), name="mdnex-worker",
                                   daemon=False)  # non-daemonic: a work function may start its own child process
        # A forked worker should not collect the parent's objects: their finalizers (native torch /
        # OpenCV buffers) may call into thread pools that a fork does not copy. gc.freeze moves all
        # that is alive now into a generation the collector skips, in the child too.
        gc.freeze()
        try:
            self.process.start()
        finally:
            gc.unfreeze()
        child.close()  # so that only the worker holds its end and its exit shows as EOF here
        self.busy = False
        self.stopping = False
        self.item: Any = None

    def assign(self, todo: deque[Any]) -> Iterator[tuple[Any, BaseException]]:
        """Send the next item of ``todo``, or stop the worker when there is none; yield items that cannot be sent."""
        while todo and self.process.exitcode is None:  # a worker seen dead gets nothing: its replacement will
            item = todo.popleft()
            try:
                data = pickle.dumps(item, _PICKLE)
            except Exception as e:
                yield item, e
                continue
            try:
                self.conn.send_bytes(data)
            except OSError:  # the worker has just died: the item waits for its replacement
                todo.appendleft(item)
                return
            self.busy, self.item = True, item
            return
        if not todo:
            self.stopping = True
            try:
                self.conn.send_bytes(_STOP)
            except OSError:
                pass  # already gone; reaped all the same

    def receive(self, describe: Callable[[Any], str]) -> tuple[bool, Any]:
        """(True, result) when the worker sent one; else it ended: (False, WorkerDied, or None if it held nothing)."""
        if self.conn.poll():
            try:
                data = self.conn.recv_bytes()
            except (EOFError, OSError):
                data = None  # the worker is gone
            if data is not None:
                self.busy = False
                try:
                    return True, pickle.loads(data)
                except Exception as e:
                    return True, RuntimeError(f"the result of {describe(self.item)} could not be unpickled: "
                                              f"{type(e).__name__}: {e}")
        self.reap()
        return False, WorkerDied(describe(self.item), self.process.exitcode) if self.busy else None

    def reap(self) -> None:
        """Wait for the process to end (killing it after ``STOP_GRACE_S``), so no zombie is left."""
        self.process.join(STOP_GRACE_S)
        if self.process.exitcode is None:
            self.process.kill()
            self.process.join()
        self.conn.close()


def _run_pool(fn: Callable[[Any], Any], items: list, workers: int,
              describe: Callable[[Any], str]) -> Iterator[tuple[Any, Any]]:
    ctx = multiprocessing.get_context(START_METHOD)
    todo = deque(items)
    live: list[_Worker] = []      # started and not told to stop
    stopped: list[_Worker] = []   # told to stop; reaped at the end

    def feed(w: _Worker) -> Iterator[tuple[Any, BaseException]]:
        yield from w.assign(todo)
        if w.stopping:
            live.remove(w)
            stopped.append(w)

    try:
        live.extend(_Worker(ctx, fn) for _ in range(workers))
        for w in list(live):
            yield from feed(w)
        while live:
            ready = set(wait([x for w in live for x in (w.conn, w.process.sentinel)]))
            for w in [w for w in live if w.conn in ready or w.process.sentinel in ready]:
                item = w.item
                got, result = w.receive(describe)
                if not got:  # the worker ended: a replacement takes over while there is work left
                    live.remove(w)
                    if todo:
                        w = _Worker(ctx, fn)
                        live.append(w)
                        yield from feed(w)
                    if result is None:
                        continue
                else:
                    yield from feed(w)  # the next item first, so the worker runs while the consumer works
                yield item, result
    finally:
        for w in live:  # still at work only when the consumer stopped early
            w.process.terminate()
        for w in live + stopped:
            w.reap()


def _run_ray(fn, items, workers, address, bar):
    try:
        import ray
    except ImportError:
        raise MdnexError("--executor ray", "Ray is not installed; pip install 'mdnex[ray]'") from None
    started = False
    if not ray.is_initialized():
        kwargs = {"address": address} if address else {"num_cpus": workers}
        # workers import work functions by module name: give them the driver's import path
        path = os.pathsep.join(p for p in sys.path if p)
        ray.init(ignore_reinit_error=True, include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": {"PYTHONPATH": path}}, **kwargs)
        started = True
    try:
        remote = ray.remote(num_cpus=1, max_retries=2)(_call)
        refs = {remote.remote(fn, item): item for item in items}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                try:
                    result = ray.get(ref)
                except Exception as e:
                    result = e
                bar.update(1)
                yield refs[ref], result
    finally:
        if started:
            ray.shutdown()


def _call(fn, item):
    try:
        return fn(item)
    except Exception as e:
        return e
