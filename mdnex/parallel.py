"""One executor abstraction for converters and the evaluator.

``run_items(fn, items)`` runs ``fn(item)`` for every work item (a scene, a file, a group
of episodes) in-process (``workers=1``), in a local process pool, or on a Ray cluster
(``executor="ray"``, the ``ray`` extra). Work functions write their results atomically
themselves, so a lost worker only costs its item. Results come back as
``(item, result_or_exception)`` in completion order.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

from mdnex.errors import MdnexError

EXECUTORS = ("local", "ray")


def _progress(total: int, desc: str | None, quiet: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=quiet or desc is None, unit="item", leave=False)


def run_items(fn: Callable[[Any], Any], items: Iterable[Any], workers: int = 1, executor: str = "local",
              address: str | None = None, desc: str | None = None, quiet: bool = False) -> Iterator[tuple[Any, Any]]:
    """Yield ``(item, fn(item))``, or ``(item, exception)`` when ``fn`` raised."""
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
            with ProcessPoolExecutor(max_workers=min(workers, len(items))) as pool:
                futures = {pool.submit(fn, item): item for item in items}
                for fut in as_completed(futures):
                    try:
                        result = fut.result()
                    except Exception as e:
                        result = e
                    bar.update(1)
                    yield futures[fut], result
    finally:
        bar.close()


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
