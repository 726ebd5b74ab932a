"""Model plugins in a child process: a hang, crash or exit of the plugin fails its query, not the run.

``SandboxedModel(spec, budget_s)`` starts one child process that builds the plugin from its
``ModelSpec`` and serves ``reset``/``act`` over a socket pair (pickled ``EpisodeInfo`` lists,
``Observations`` and ``Actions``; large arrays such as BEV crops travel out of band, see
``_send_msg``). The parent reads the model's metadata (name, inputs,
privilege, identity record) from the child, so the model is built once, and keeps every
check of :mod:`mdnex.eval.guard`.

Contained, each as a one-line reason (a :class:`SandboxFault`): an exception, ``SystemExit``
or ``KeyboardInterrupt`` raised by the plugin (caught in the child); the child's death
(``os._exit``, a segfault, the out-of-memory killer), named by exit code or signal; a call
past its hard time limit, after which the child is killed (SIGKILL). The child ignores SIGINT:
the user's Ctrl-C is the parent's. The sandbox contains faults; it is no security boundary
(the plugin runs as the same user).

Hard limit per call [s]: ``--query-timeout`` when given, for every reset and act call (the
model build gets at least ``STARTUP_ALLOWANCE_S``); otherwise the latency budget in force
times the episodes of the call, at least ``MIN_QUERY_LIMIT_S`` (``NO_BUDGET_LIMIT_S`` when
the budget is 0, "none"), and ``STARTUP_ALLOWANCE_S`` for the model build, every reset and
the first act of each child. The guard's latency budget still fails a slow query that
finishes within the hard limit.

After a death or timeout the next call starts a fresh child and first re-sends the reset
infos of the episodes still running (:meth:`SandboxedPlugin.running`): the plugin's
per-episode state starts over from its reset.
"""

from __future__ import annotations

import io
import os
import pickle
import select
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from mdnex.errors import MdnexError
from mdnex.plugin import EpisodeInfo, ModelSpec
from mdnex.sim.observation import Actions, Observations

STARTUP_ALLOWANCE_S = 120.0
"""Hard limit [s] for the model build, each reset and the first act() of each child (imports,
weights, CUDA context, JIT); ``--query-timeout`` overrides it for reset and act."""
MIN_QUERY_LIMIT_S = 1.0
"""The budget-derived hard limit of an act() call is at least this [s]: below it a timeout would
measure the machine (IPC, a loaded CPU), not the plugin; the budget itself still fails slow queries."""
NO_BUDGET_LIMIT_S = 600.0
"""Hard limit [s] of an act() call when the latency budget is 0 (none) and no ``--query-timeout``."""
CLOSE_WAIT_S = 5.0
"""How long [s] the parent waits for the child to exit (on close, or after its socket ended) before SIGKILL."""

# Start method: a fresh interpreter (subprocess + inherited socket, the same isolation as
# multiprocessing's "spawn"). Measured to a built pure-pursuit on the 2-core dev box (shared with
# other jobs, load 4-7): fork 0.04-0.2 s, a fresh interpreter 0.8-2.5 s (python start +
# numpy/pandas imports), multiprocessing's spawn and an unpreloaded forkserver alike. fork is
# unsafe here: a parent that has threads
# (torch/OpenMP pools, pyarrow's pool, tqdm's monitor, die_with_parent's watcher) can fork a child
# that deadlocks on a lock copied while held. forkserver is one global server per process that a
# forked pool worker cannot reuse (its pid is not the worker's child) and it re-parents the
# child away from the process it serves. A plain subprocess also skips spawn's re-import of the
# parent's __main__ and its resource tracker. evaluate_item starts the child before it loads
# the episodes, so most of the start overlaps with that work.
_BOOTSTRAP = (
    "import sys\n"
    "from mdnex.lifetime import die_with_parent\n"
    "die_with_parent(int(sys.argv[2]))\n"
    "import signal\n"
    "signal.signal(signal.SIGINT, signal.SIG_IGN)\n"
    "from mdnex.eval.sandbox import child_main\n"
    "child_main(int(sys.argv[1]))\n"
    "import atexit, os\n"
    "atexit._run_exitfuncs()\n"
    "sys.stdout.flush()\n"
    "sys.stderr.flush()\n"
    "os._exit(0)\n"
)
"""The child's program: the parent watch and SIGINT come before any import that could take time. At
the end the plugin's atexit handlers run, but not the interpreter's teardown of every module
(0.6 s with pandas loaded, per work item), as in multiprocessing's forked children."""

_WHAT = {"build": "model build", "reset": "reset", "act": "query"}
_DURING = {"build": "while building the model", "reset": "during reset()", "act": "during act()"}


class SandboxFault(Exception):
    """A plugin call that failed in or with the child; ``str()`` is the one-line reason."""


class SandboxTimeout(SandboxFault):
    """A call past its hard limit (the child was killed): a latency fault of the whole call."""


@dataclass(frozen=True)
class ModelMeta:
    """What the parent needs of the model built in the child."""

    name: str
    inputs: tuple[str, ...]
    privileged: bool
    identity: dict
    lineage: dict | None = None


@dataclass(frozen=True)
class _NotActions:
    """act() returned something else than Actions: its type name, never the object (plugin code)."""

    type_name: str


_READABLE = {("mdnex.sim.observation", "Actions"), ("mdnex.eval.sandbox", "ModelMeta"),
             ("mdnex.eval.sandbox", "_NotActions")}
_READABLE_BUILTINS = frozenset({"complex", "frozenset", "set", "bytearray"})


class _AnswerUnpickler(pickle.Unpickler):
    """Reads the child's answers: numpy, ``Actions`` and this module's records, so that no plugin
    module is imported into the parent (the plugin runs its own code only in the child)."""

    def find_class(self, module: str, name: str) -> Any:
        if (module == "numpy" or module.startswith("numpy.") or (module, name) in _READABLE
                or (module == "builtins" and name in _READABLE_BUILTINS)):
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"{module}.{name} does not cross the sandbox")


def _signal_name(num: int) -> str:
    try:
        return signal.Signals(num).name
    except ValueError:
        return str(num)


class SandboxedPlugin:
    """The plugin API (``reset``, ``act``) served by a child process; see the module docstring.

    ``budget_s``: the per-episode latency budget in force [s] (0 = none); ``query_timeout_s``:
    the hard limit of every reset/act call [s] instead of the one derived from the budget.
    """

    def __init__(self, spec: ModelSpec, budget_s: float, query_timeout_s: float | None = None):
        self.spec = spec
        self.budget_s = float(budget_s)
        self.query_timeout_s = None if query_timeout_s is None else float(query_timeout_s)
        self.restarts = 0
        """Children started after a death or timeout."""
        self.last_call_s = 0.0
        """Wall time [s] of the last reset/act exchange with the child, without a restart before it."""
        self._proc: subprocess.Popen | None = None
        self._sock: socket.socket | None = None
        self._meta: ModelMeta | None = None
        self._t_start = 0.0
        self._acted = False  # the current child answered an act(); its first one gets the startup allowance
        self._busy = False  # a request is in flight (close() then kills rather than waits)
        self._live: dict[str, EpisodeInfo] = {}  # reset infos of the running episodes, re-sent on restart

    # --- the plugin API -------------------------------------------------------------------

    def reset(self, infos: Sequence[EpisodeInfo]) -> None:
        """Batched reset in the child; raises SandboxFault."""
        infos = list(infos)
        self.last_call_s = 0.0
        self._ensure_child()
        self._request("reset", infos, self._reset_limit())
        self._live.update((i.episode_id, i) for i in infos)

    def act(self, obs: Observations) -> Any:
        """Batched act in the child: its ``Actions`` (else a stand-in named like its answer); raises SandboxFault."""
        self.last_call_s = 0.0
        self._ensure_child()
        try:
            out = self._request("act", obs, self._act_limit(len(obs)))
        finally:
            self._acted = self._proc is not None
        if isinstance(out, _NotActions):
            return type(out.type_name, (), {})()  # the guard's "act() returned X, not Actions"
        return out

    def running(self, episode_ids: Iterable[str]) -> None:
        """Keep only these episodes' reset infos for a restart (the others ended)."""
        keep = set(episode_ids)
        self._live = {e: info for e, info in self._live.items() if e in keep}

    @property
    def cold(self) -> bool:
        """The next act() is the first of a fresh child (lazy initialisation: exempt from the latency budget)."""
        return self._proc is None or not self._acted

    @property
    def meta(self) -> ModelMeta:
        """The model's metadata; waits for the first child's model build (MdnexError when it fails)."""
        if self._meta is None:
            self._first_build()
        return self._meta

    # --- the child process -----------------------------------------------------------------

    def start(self) -> None:
        """Start a child and send it the model to build; returns at once (:attr:`meta` waits)."""
        mine, theirs = socket.socketpair()
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", _BOOTSTRAP, str(theirs.fileno()), str(os.getpid())],
                pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL)  # the plugin never reads our terminal
        except OSError as e:
            mine.close()
            raise MdnexError(self.spec.model, f"cannot start the plugin process ({e})") from None
        finally:
            theirs.close()
        self._sock = mine
        self._t_start = time.perf_counter()
        self._acted = False
        self._busy = True  # the build is in flight until _await_ready
        try:
            _send_msg(mine, ("build", list(sys.path), self.spec))  # the child imports what the parent can
        except OSError:
            pass  # the child is already gone: _await_ready reports how it ended

    def close(self) -> None:
        """End the child: ask it to exit, reap it (SIGKILL after CLOSE_WAIT_S, at once mid-call), close the pipe."""
        proc, sock = self._proc, self._sock
        if proc is None:
            return
        self._proc = self._sock = None
        try:
            if not self._busy:
                try:
                    _send_msg(sock, ("close", None))
                    proc.wait(timeout=CLOSE_WAIT_S)
                except (OSError, subprocess.TimeoutExpired):
                    pass
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            sock.close()
            self._busy = False

    def _first_build(self) -> None:
        """Start (when not yet started) and await the first child; a failed build raises MdnexError."""
        if self._proc is None:
            self.start()
        try:
            self._await_ready()
        except SandboxFault as e:
            raise MdnexError(self.spec.model, str(e)) from None

    def _await_ready(self) -> None:
        kind, value = self._receive("build", self._build_limit(), self._t_start)
        self._busy = False
        if kind != "ready":  # "error": (where, what) of the build; "fault": the metadata did not pickle
            where, what = value if kind == "error" else (self.spec.model, value)
            self.close()
            raise MdnexError(where, what)
        self._meta = value

    def _ensure_child(self) -> None:
        """After a death or timeout: a fresh child, with the running episodes' reset infos re-sent."""
        if self._meta is None:
            self._first_build()
            return
        if self._proc is not None:
            return
        self.restarts += 1
        try:
            self.start()
            self._await_ready()
            if self._live:
                self._request("reset", list(self._live.values()), self._reset_limit())
        except (SandboxFault, MdnexError) as e:
            self.close()
            raise SandboxFault(f"plugin restart failed: {e}") from None

    def _request(self, op: str, payload: Any, limit_s: float) -> Any:
        """One request and its answer within ``limit_s`` [s]; raises SandboxFault."""
        t0 = time.perf_counter()
        self._busy = True
        try:
            try:
                _send_msg(self._sock, (op, payload))
            except OSError:  # the child died before it took the request
                raise self._died(op) from None
            kind, value = self._receive(op, limit_s, t0)
        finally:
            self.last_call_s = time.perf_counter() - t0
            self._busy = False
        if kind == "fault":
            raise SandboxFault(value)
        return value

    def _receive(self, op: str, limit_s: float, t0: float) -> tuple[str, Any]:
        poller = select.poll()
        poller.register(self._sock, select.POLLIN)
        if not poller.poll(max(0.0, limit_s - (time.perf_counter() - t0)) * 1000):  # readable also at EOF
            self._busy = True  # kill, do not wait: the child is stuck in the plugin
            self.close()
            raise SandboxTimeout(f"plugin {_WHAT[op]} timed out after {limit_s:.1f} s (hard limit; --query-timeout)")
        try:
            head, buffers = _recv_frames(self._sock)
        except (EOFError, OSError):
            raise self._died(op) from None
        try:
            return _AnswerUnpickler(io.BytesIO(head), buffers=buffers).load()
        except (pickle.UnpicklingError, AttributeError, ImportError, EOFError, ValueError, TypeError) as e:
            raise SandboxFault(f"act() returned what the harness does not read back ({e}); "
                               "return Actions of numpy arrays and strings") from None

    def _died(self, op: str) -> SandboxFault:
        """The reason for a child that ended (its pipe closed), once it is reaped."""
        proc = self._proc
        try:
            rc = proc.wait(timeout=CLOSE_WAIT_S)
        except subprocess.TimeoutExpired:
            self._busy = True
            self.close()
            return SandboxFault(f"plugin process closed its pipe {_DURING[op]}")
        self.close()
        if rc < 0:
            hint = ", e.g. out of memory" if -rc == signal.SIGKILL else ""
            return SandboxFault(f"plugin process died (signal {_signal_name(-rc)}{hint}) {_DURING[op]}")
        return SandboxFault(f"plugin process exited with code {rc} {_DURING[op]}")

    # --- hard limits [s] --------------------------------------------------------------------

    def _build_limit(self) -> float:
        return max(STARTUP_ALLOWANCE_S, self.query_timeout_s or 0.0)

    def _reset_limit(self) -> float:
        return STARTUP_ALLOWANCE_S if self.query_timeout_s is None else self.query_timeout_s

    def _act_limit(self, n: int) -> float:
        if self.query_timeout_s is not None:
            return self.query_timeout_s
        limit = max(self.budget_s * n, MIN_QUERY_LIMIT_S) if self.budget_s > 0 else NO_BUDGET_LIMIT_S
        return limit if self._acted else max(limit, STARTUP_ALLOWANCE_S)


class SandboxedModel:
    """The counterpart of :class:`mdnex.plugin.LoadedModel` whose plugin runs in a child process.

    The child starts at construction; the metadata properties wait for its model build. Use as a
    context manager (or call :meth:`close`) so the child ends with the work item. Create it, and
    make every call, from a long-lived thread (the main thread): the child's kernel death signal
    fires when the thread that started it ends (:mod:`mdnex.lifetime`).
    """

    def __init__(self, spec: ModelSpec, budget_s: float, query_timeout_s: float | None = None):
        self.plugin = SandboxedPlugin(spec, budget_s, query_timeout_s)
        self.plugin.start()

    @property
    def name(self) -> str:
        return self.plugin.meta.name

    @property
    def inputs(self) -> frozenset[str]:
        return frozenset(self.plugin.meta.inputs)

    @property
    def privileged(self) -> bool:
        return self.plugin.meta.privileged

    def identity(self) -> dict:
        """The ``model`` record of results, as :meth:`LoadedModel.identity` gives it in the child."""
        return dict(self.plugin.meta.identity)

    def training_lineage(self) -> dict | None:
        """What the model was trained on, as :meth:`LoadedModel.training_lineage` gives it in the child."""
        return self.plugin.meta.lineage

    def close(self) -> None:
        self.plugin.close()

    def __enter__(self) -> SandboxedModel:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- the child ------------------------------------------------------------------------------


def _wire(out: Any) -> Any:
    """The answer as it crosses the pipe: a plain Actions (a subclass is plugin code), else its type name."""
    if not isinstance(out, Actions):
        return _NotActions(type(out).__name__)
    expl = out.explanation
    if expl is not None and not isinstance(expl, (str, tuple, list)):
        try:
            expl = tuple(expl)  # a generator or array of strings reads like a tuple in the guard
        except TypeError:
            pass
    if type(out) is Actions and expl is out.explanation:
        return out
    return Actions(out.steer_rad, out.speed_norm, expl, out.confidence)


_FRAME = struct.Struct("<QQ")
"""A message's frame: pickle length [bytes], number of out-of-band buffers; then their lengths."""
_OUT_OF_BAND_BYTES = 1 << 16
"""Contiguous buffers from this size on travel beside the pickle: a (16, 13, 256, 256) BEV batch
is copied twice (into the socket and out of it) instead of five times with an in-band pickle."""


def _encode(obj: Any) -> list[bytes | memoryview]:
    """One message: frame + pickle (protocol 5), then the large contiguous buffers (numpy arrays) out of band."""
    buffers: list[memoryview] = []

    def in_band(buf: pickle.PickleBuffer) -> bool:
        raw = buf.raw()
        if raw.nbytes < _OUT_OF_BAND_BYTES:
            return True
        buffers.append(raw)
        return False

    head = pickle.dumps(obj, protocol=5, buffer_callback=in_band)
    sizes = struct.pack(f"<{len(buffers)}Q", *(b.nbytes for b in buffers))
    return [_FRAME.pack(len(head), len(buffers)) + sizes + head, *buffers]


def _send_msg(sock: socket.socket, obj: Any) -> None:
    for part in _encode(obj):
        sock.sendall(part)


def _recv_exact(sock: socket.socket, n: int) -> bytearray:
    buf = bytearray(n)  # writable: arrays read back out of band stay writable, as in-process
    view = memoryview(buf)
    got = 0
    while got < n:
        k = sock.recv_into(view[got:])
        if k == 0:
            raise EOFError("the other end closed the socket")
        got += k
    return buf


def _recv_frames(sock: socket.socket) -> tuple[bytearray, list[bytearray]]:
    """One message as written by :func:`_send_msg`: the pickle and its out-of-band buffers."""
    n_head, n_buffers = _FRAME.unpack(_recv_exact(sock, _FRAME.size))
    sizes = struct.unpack(f"<{n_buffers}Q", _recv_exact(sock, 8 * n_buffers))
    head = _recv_exact(sock, n_head)
    return head, [_recv_exact(sock, n) for n in sizes]


def _reply(sock: socket.socket, reply: tuple[str, Any]) -> None:
    try:
        parts = _encode(reply)
    except Exception as e:  # e.g. a lambda in the answer
        reason = " ".join(f"act() returned what cannot be sent to the harness ({type(e).__name__}: {e})".split())
        parts = _encode(("fault", reason[:300]))
    for part in parts:
        sock.sendall(part)


def _recv_msg(sock: socket.socket) -> Any:
    """One message from the parent (trusted, so a plain unpickler)."""
    head, buffers = _recv_frames(sock)
    return pickle.loads(head, buffers=buffers)


def child_main(fd: int) -> None:
    """The child's program after the bootstrap: serve the parent on the socket ``fd`` until it says close."""
    sock = socket.socket(fileno=fd)
    try:
        _serve(sock)
    except (EOFError, OSError):  # the parent closed the socket or is gone: nobody to answer
        pass


def _serve(sock: socket.socket) -> None:
    """Build the plugin from the spec the parent sends, then answer reset/act requests until "close"."""
    from mdnex.eval.guard import fault_reason  # here: the guard imports this module

    _, sys_path, spec = _recv_msg(sock)
    sys.path[:] = sys_path
    try:
        loaded = spec.build()
        meta = ModelMeta(loaded.name, tuple(sorted(loaded.inputs)), loaded.privileged, loaded.identity(),
                         loaded.training_lineage())
    except MdnexError as e:
        _reply(sock, ("error", (e.where, e.what)))
        return
    except BaseException as e:  # a SystemExit in a constructor is a build failure, reported like one
        _reply(sock, ("error", (spec.model, f"building the model failed: {fault_reason(e)}")))
        return
    _reply(sock, ("ready", meta))
    plugin = loaded.plugin
    while True:
        op, payload = _recv_msg(sock)
        if op == "close":
            return
        try:
            out = plugin.reset(payload) if op == "reset" else plugin.act(payload)
            reply = ("ok", None if op == "reset" else _wire(out))
        except BaseException as e:  # exit and interrupt included: the plugin's fault, never the child's end
            reply = ("fault", fault_reason(e))
        _reply(sock, reply)
