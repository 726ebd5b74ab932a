"""The local pool: workers die with their parent, and a lost worker costs only its item."""

from __future__ import annotations

import multiprocessing
import os
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from mdnex.parallel import ITEM_DESC_MAX, WorkerDied, describe_item, run_items

pytestmark = pytest.mark.chaos

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent
ITEM_S = 0.2
HOLD_S = 60.0
"""How long [s] one item of the kill-the-parent case takes."""
GONE_S = 3.0
"""How long [s] workers may take to end after their parent was killed."""
HOLD_S = 30.0
"""How long [s] a held item sleeps unless its worker is killed."""
KILL, EXIT3, RAISE = "kill-me", "exit-3", "raise"


def work(item):
    """Square a number; the named items kill their worker, exit it with code 3, or raise."""
    if item == KILL:
        os.kill(os.getpid(), signal.SIGKILL)
    if item == EXIT3:
        os._exit(3)
    if item == RAISE:
        raise KeyError("no such thing")
    return item * item


def hold_or_square(item):
    """Square a number; ``("hold", folder)`` writes the worker's pid to ``folder/held`` and sleeps ``HOLD_S``."""
    if isinstance(item, tuple):
        Path(item[1], "held").write_text(str(os.getpid()))
        time.sleep(HOLD_S)
        return "woke up"
    time.sleep(0.02)
    return item * item


def worker_pid(item):
    """The worker's pid, after ``item`` seconds."""
    time.sleep(item)
    return os.getpid()


def pid_or_die(item):
    """The worker's pid after a short while; ``KILL`` kills the worker."""
    if item == KILL:
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(0.05)
    return os.getpid()


def write_slowly(item):
    """Write ``pid-<pid>`` once per worker, then ``item-<i>`` after ``ITEM_S``."""
    out, i = item
    Path(out, f"pid-{os.getpid()}").touch()
    time.sleep(ITEM_S)
    Path(out, f"item-{i}").touch()
    return i


def write_and_hold(item):
    """Write ``pid-<pid>``, then hold the item for ``HOLD_S``: the run cannot end on its own before a
    test has interrupted it, however slowly a loaded machine schedules the test."""
    out, i = item
    Path(out, f"pid-{os.getpid()}").touch()
    time.sleep(HOLD_S)
    return i


def _grandchild() -> None:
    time.sleep(0.01)


def start_child(item):
    """Start and join a multiprocessing child: only a non-daemonic worker may."""
    p = multiprocessing.get_context().Process(target=_grandchild)
    p.start()
    p.join()
    return p.exitcode


def _alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie counts as gone: it can write nothing)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


def _until(cond, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


def _results(items, workers=2, **kw):
    return dict(run_items(work, items, workers=workers, **kw))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("kernel", [True, False], ids=["pdeathsig", "poll-fallback"])
def test_kill_9_of_the_parent_ends_the_workers(tmp_path, kernel):
    script = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(TESTS)!r})
        import mdnex.lifetime
        from mdnex.parallel import run_items
        if not {kernel}:  # as where prctl is missing: only the parent-watch thread ends the workers
            mdnex.lifetime._kernel_death_signal = lambda: False
        from test_parallel_lifetime import write_slowly
        for _ in run_items(write_slowly, [({str(tmp_path)!r}, i) for i in range(40)], workers=2):
            pass
    """)
    parent = subprocess.Popen([sys.executable, "-c", script], cwd=REPO)
    try:
        assert _until(lambda: len(list(tmp_path.glob("item-*"))) >= 2 and len(list(tmp_path.glob("pid-*"))) == 2, 20), \
            "the workers did not start"
        pids = [int(p.name.split("-")[1]) for p in tmp_path.glob("pid-*")]
        assert all(_alive(p) for p in pids)
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        t0 = time.monotonic()
        assert _until(lambda: not any(_alive(p) for p in pids), GONE_S), f"workers {pids} outlived their parent"
        gone_s = time.monotonic() - t0
        written = sorted(p.name for p in tmp_path.iterdir())
        time.sleep(3 * ITEM_S)
        assert sorted(p.name for p in tmp_path.iterdir()) == written, "files appeared after the workers' death"
        print(f"{'pdeathsig' if kernel else 'poll fallback'}: workers {pids} gone {gone_s:.2f} s after kill -9 of "
              f"the parent; "
              f"{len(written) - 2} of 40 items written, none after")
    finally:
        parent.kill()
        parent.wait()


def test_a_worker_killed_by_sigkill_costs_only_its_item():
    items = [0, 1, 2, KILL, 4, 5, 6, 7]
    res = _results(items)
    assert sorted(res, key=str) == sorted(items, key=str)
    err = res.pop(KILL)
    assert isinstance(err, WorkerDied) and err.exitcode == -signal.SIGKILL
    assert str(err) == "worker process died (signal SIGKILL) while running kill-me"
    assert res == {i: i * i for i in res}
    print(err)


def test_a_worker_that_exits_costs_only_its_item():
    res = _results([0, 1, EXIT3, 3, 4, 5])
    err = res.pop(EXIT3)
    assert isinstance(err, WorkerDied) and err.exitcode == 3
    assert str(err) == "worker process died (exit code 3) while running exit-3"
    assert res == {i: i * i for i in (0, 1, 3, 4, 5)}
    print(err)


def test_a_worker_killed_from_outside_costs_only_its_item(tmp_path):
    hold = ("hold", str(tmp_path))
    gen = run_items(hold_or_square, [hold, *range(8)], workers=2)
    first = next(gen)  # the other worker's first result: the held item is in flight by now
    assert _until(lambda: (tmp_path / "held").exists(), 10)
    os.kill(int((tmp_path / "held").read_text()), signal.SIGKILL)
    t0 = time.monotonic()
    res = dict([first, *gen])
    assert time.monotonic() - t0 < HOLD_S / 2
    err = res.pop(hold)
    assert str(err) == f"worker process died (signal SIGKILL) while running {describe_item(hold)}"
    assert res == {i: i * i for i in range(8)}
    print(err)


def test_every_worker_dying_still_finishes_the_rest():
    res = _results([KILL, EXIT3, 2, 3, 4], workers=2)
    assert isinstance(res[KILL], WorkerDied) and isinstance(res[EXIT3], WorkerDied)
    assert (res[2], res[3], res[4]) == (4, 9, 16)


def test_an_exception_in_fn_comes_back_as_itself():
    res = _results([0, RAISE, 2, 3])
    err = res.pop(RAISE)
    assert type(err) is KeyError and err.args == ("no such thing",)
    assert res == {0: 0, 2: 4, 3: 9}
    print(f"{type(err).__name__}: {err}")


def test_one_worker_and_two_give_the_same_results():
    items = [*range(6), RAISE]
    one = {k: repr(v) for k, v in _results(items, workers=1).items()}
    two = {k: repr(v) for k, v in _results(items, workers=2).items()}
    assert one == two and one[5] == "25" and one[RAISE] == "KeyError('no such thing')"


def test_the_message_describes_an_item_briefly():
    res = dict(run_items(work, [1, KILL, 2], workers=2, describe=lambda it: f"<{it}>"))
    assert str(res[KILL]) == "worker process died (signal SIGKILL) while running <kill-me>"


@dataclass(frozen=True)
class Batch:
    dataset: str
    episode_ids: tuple[str, ...]


def test_the_default_description_is_short():
    batch = Batch("/data/" + "x" * 200, tuple(f"scene-{i:04d}" for i in range(16)))
    text = describe_item(batch)
    assert text.startswith("Batch(dataset='/data/") and "episode_ids=('scene-0000'" in text
    assert len(text) <= ITEM_DESC_MAX and len(describe_item("/d/" * 100 + "f.json")) <= ITEM_DESC_MAX
    assert describe_item("/d/" * 100 + "f.json").endswith("/d/f.json") and describe_item("scene-0001") == "scene-0001"
    print(text)


def test_closing_the_generator_stops_and_reaps_the_workers():
    gen = run_items(worker_pid, [0.0, 30.0, 30.0, 30.0], workers=2)
    _, pid = next(gen)
    children = [p.pid for p in multiprocessing.active_children()]
    assert pid in children and len(children) == 2
    t0 = time.monotonic()
    gen.close()
    assert time.monotonic() - t0 < GONE_S
    assert not any(Path(f"/proc/{p}").exists() for p in children), "a worker is left, or a zombie"
    assert not multiprocessing.active_children()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_ctrl_c_in_the_parent_stops_and_reaps_the_workers(tmp_path):
    script = textwrap.dedent(f"""
        import pathlib, signal, sys
        # as in a terminal: a process started in the background of a non-interactive shell inherits
        # SIGINT ignored, and Python then never raises KeyboardInterrupt
        signal.signal(signal.SIGINT, signal.default_int_handler)
        sys.path.insert(0, {str(TESTS)!r})
        from mdnex.parallel import run_items
        from test_parallel_lifetime import write_and_hold
        try:
            for _ in run_items(write_and_hold, [({str(tmp_path)!r}, i) for i in range(4)], workers=2):
                pass
        except KeyboardInterrupt:
            pids = [p.name.split("-")[1] for p in pathlib.Path({str(tmp_path)!r}).glob("pid-*")]
            print("left:", [p for p in pids if pathlib.Path("/proc", p).exists()])
    """)
    parent = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        assert _until(lambda: len(list(tmp_path.glob("pid-*"))) == 2, 20), "the workers did not start"
        parent.send_signal(signal.SIGINT)
        out, _ = parent.communicate(timeout=10)
    finally:
        parent.kill()
        parent.wait()
    assert out.strip() == "left: []", f"exit code {parent.returncode}"


def test_workers_may_start_children_of_their_own():
    assert dict(run_items(start_child, [0, 1, 2], workers=2)) == {0: 0, 1: 0, 2: 0}


def test_a_replacement_worker_takes_over():
    pids = dict(run_items(pid_or_die, [0, 1, 2, 3, KILL, 5, 6, 7, 8, 9], workers=2))
    assert isinstance(pids.pop(KILL), WorkerDied) and len(pids) == 9
    assert len(set(pids.values())) == 3, "two workers and the one that replaced the killed one"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_kill_9_of_a_converter_leaves_no_workers_and_a_rerun_completes(tmp_path):
    import mdnex
    from mdnex.converters.nuscenes.minimal import write_dataroot

    n = 6
    data = write_dataroot(tmp_path / "nus", n_scenes=n)
    ledger, out = tmp_path / "ds" / "ledger", tmp_path / "ds"
    cmd = [sys.executable, "-c", "from mdnex.cli import main; main()", "convert", "nuscenes", "--dataroot", str(data),
           "--out", str(out), "--workers", "2", "-q"]

    def done() -> int:
        return len(list(ledger.glob("scene-*"))) if ledger.is_dir() else 0

    parent = subprocess.Popen(cmd, cwd=REPO)
    try:
        assert _until(lambda: done() >= 1, 60), "no scene was converted"
        workers = [int(p) for f in Path(f"/proc/{parent.pid}/task").glob("*/children") for p in f.read_text().split()]
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    finally:
        parent.kill()
        parent.wait()
    assert len(workers) == 2
    before = done()
    assert before < n, "the conversion ended before the kill: nothing was tested"
    assert _until(lambda: not any(_alive(p) for p in workers), GONE_S), f"workers {workers} outlived their parent"
    time.sleep(1.0)
    assert done() == before, "ledger entries appeared after the parent was killed"
    rerun = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert rerun.returncode == 0, rerun.stderr
    assert done() == n and len(mdnex.open_dataset(out).episodes) == n
    print(f"killed with {before} of {n} scenes done; workers {workers} gone; rerun: {rerun.stdout.strip()}")


def test_an_mdnex_error_from_a_worker_keeps_its_one_line_message():
    import pickle

    from mdnex.errors import FormatVersionError, MdnexError

    for cls in (MdnexError, FormatVersionError):
        e = pickle.loads(pickle.dumps(cls("scene-0003", "truncated  file")))
        assert type(e) is cls and str(e) == "scene-0003: truncated file"
