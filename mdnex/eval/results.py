"""Per-episode result records and the results folder layout (atomic, resumable).

Layout of an evaluation output folder::

    DIR/
      run.json                   identity of the run: model id + config hash, rules hash,
                                 dataset fingerprint, mode (a rerun must match it)
      summary.json               aggregate metrics + provenance (rewritten at the end):
                                 mdnex.eval.summary.RunSummary.to_dict()
      episodes.parquet           one row per episode: outcome headline (success, spl, termination,
                                 infractions), status and fault reason (for tables and paired tests)
      episodes/<id>.parquet      one row per query step (STEPS_SCHEMA): trajectory, action,
                                 explanation, latency; schema metadata ``mdnex.result``: the
                                 outcome headline, so the file stands alone
      episodes/<id>.json         EpisodeResult.to_dict(): outcome (lossless), status, failure reason

Both JSON files carry ``schema_version`` (:data:`SCHEMA_VERSION`); readers go through
:func:`load_episode` and :func:`mdnex.eval.summary.read_summary`.
"""

from __future__ import annotations

import dataclasses
import io
import json
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from mdnex.errors import MdnexError
from mdnex.eval import codec
from mdnex.format.schema import conform
from mdnex.io.atomic import write_bytes_atomic, write_json_atomic
from mdnex.metrics.outcome import EpisodeOutcome
from mdnex.paths import EPISODES_TABLE, check_id

RUN_FILE = "run.json"
SUMMARY_FILE = "summary.json"
EPISODES_DIR = "episodes"
PARQUET_META_KEY = b"mdnex.result"
SCHEMA_VERSION = 2
"""Version of the results format that ``summary.json`` and ``episodes/<id>.json`` carry as
``schema_version``. Version 1 (files without the field) names record classes by module path;
version 2 by their :data:`mdnex.eval.codec.RECORD_TYPES` name."""
SCHEMA_VERSIONS = (1, 2)
"""The versions this mdnex reads."""

STEPS_SCHEMA = pa.schema([
    ("step", pa.int32()),                 # query number within the episode
    ("frame_index", pa.int32()),          # logged frame the observation came from
    ("x_m", pa.float64()), ("y_m", pa.float64()), ("yaw_rad", pa.float64()),  # pose at the query
    ("speed_mps", pa.float64()),
    ("steer_rad", pa.float64()), ("speed_norm", pa.float64()),               # the model's answer
    ("expert_steer_rad", pa.float64()), ("expert_speed_norm", pa.float64()),  # labels at that frame
    ("explanation", pa.string()),
    ("confidence", pa.float64()),
    ("latency_s", pa.float64()),          # wall time of the batched call / batch size
    ("batch_size", pa.int32()),
    ("fault", pa.string()),               # plugin fault at this step, else null
])


class ResultStatus(StrEnum):
    """``status`` of an episode result."""

    OK = "ok"
    """The episode ran without a plugin fault."""
    FAILED = "failed"
    """A plugin fault ended the episode."""
    ERROR = "error"
    """The harness could not run the episode."""


STATUSES = tuple(s.value for s in ResultStatus)
"""The values of :class:`ResultStatus`, in order."""


def schema_version(data: dict, where: str | Path) -> int:
    """The results-format version of a file's contents (no ``schema_version``: version 1, the
    files written before the field existed); an unknown version is an MdnexError naming ``where``."""
    v = data.get("schema_version", 1)
    if isinstance(v, bool) or v not in SCHEMA_VERSIONS:
        raise MdnexError(where, f"results schema_version {v!r} is not supported (this mdnex reads "
                                f"{', '.join(map(str, SCHEMA_VERSIONS))}); use a newer mdnex")
    return int(v)


@dataclass
class EpisodeResult:
    """Everything recorded for one evaluated episode.

    ``outcome`` is the simulator's EpisodeOutcome (closed loop) or an open-loop record
    (dict); ``steps`` is a STEPS_SCHEMA table (None when a reader left the Parquet unread);
    ``record`` holds JSON-able extras; ``run`` is the identity of the run that wrote it (run.json).
    :meth:`to_dict` always writes the current :data:`SCHEMA_VERSION`.
    """

    episode_id: str
    mode: str
    outcome: Any
    steps: pd.DataFrame | None
    status: str = ResultStatus.OK
    reason: str | None = None
    record: dict = field(default_factory=dict)
    run: dict | None = None
    schema_version: int = SCHEMA_VERSION  # of the file it was read from

    def __post_init__(self) -> None:
        check_id(self.episode_id)
        if self.status not in STATUSES:
            raise ValueError(f"EpisodeResult.status {self.status!r}")

    def headline(self) -> dict:
        """Human-readable headline fields of the outcome (its ``to_dict()``; open loop: the record
        without its metric sums)."""
        if isinstance(self.outcome, EpisodeOutcome):
            return codec.encode(self.outcome.to_dict())
        if isinstance(self.outcome, dict):
            return {k: codec.encode(v) for k, v in self.outcome.items() if not isinstance(v, np.ndarray)
                    and k not in ("metrics", "means")}
        return {}

    def to_dict(self) -> dict:
        """The ``episodes/<id>.json`` form: everything but the steps (they are in the Parquet)."""
        return {"schema_version": SCHEMA_VERSION, "episode_id": self.episode_id, "mode": self.mode,
                "status": self.status, "reason": self.reason, "run": self.run, "summary": self.headline(),
                "record": codec.encode(self.record), "outcome": codec.encode(self.outcome)}

    @classmethod
    def from_dict(cls, data: dict, where: str | Path, steps: pd.DataFrame | None = None) -> EpisodeResult:
        """Inverse of :meth:`to_dict` for every version in :data:`SCHEMA_VERSIONS` (``summary`` is
        derived from the outcome and not read back); a bad record is an MdnexError naming ``where``."""
        version = schema_version(data, where)
        try:
            return cls(episode_id=data["episode_id"], mode=data["mode"], outcome=codec.decode(data["outcome"]),
                       steps=steps, status=data["status"], reason=data.get("reason"),
                       record=codec.decode(data.get("record") or {}), run=data.get("run"), schema_version=version)
        except KeyError as e:
            raise MdnexError(where, f"episode record without {e.args[0]!r}") from None
        except (ValueError, TypeError, AttributeError) as e:
            raise MdnexError(where, f"bad episode record: {e}") from None


def steps_table(df: pd.DataFrame) -> pa.Table:
    return conform(df, STEPS_SCHEMA, "evaluation steps")


def episode_paths(out: Path, episode_id: str) -> tuple[Path, Path]:
    """``(episodes/<id>.parquet, episodes/<id>.json)`` of a results folder."""
    d = Path(out) / EPISODES_DIR
    check_id(episode_id)
    return d / f"{episode_id}.parquet", d / f"{episode_id}.json"


def write_result(out: Path, res: EpisodeResult, run_id: dict) -> None:
    """Write one episode's Parquet then its JSON (the JSON's presence marks the episode done)."""
    pq_path, js_path = episode_paths(out, res.episode_id)
    buf = io.BytesIO()
    table = steps_table(res.steps)
    head = {"schema_version": SCHEMA_VERSION, "episode_id": res.episode_id, "mode": res.mode,
            "status": res.status, "reason": res.reason, "outcome": res.headline()}
    # the outcome and its infractions travel inside the Parquet too, so the file stands alone
    table = table.replace_schema_metadata({PARQUET_META_KEY: json.dumps(head, default=str).encode()})
    pq.write_table(table, buf, compression="zstd")
    # atomic rename without fsync: the JSON (fsynced) marks the episode done, and a Parquet lost
    # to a crash makes read_result() treat the episode as not done
    write_bytes_atomic(pq_path, buf.getvalue(), fsync=False)
    write_json_atomic(js_path, dataclasses.replace(res, run=run_id).to_dict())


def read_json(p: Path) -> dict:
    """A results file's JSON object; unreadable or not an object: MdnexError naming ``p``."""
    try:
        obj = json.loads(Path(p).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise MdnexError(p, f"invalid JSON: {e}") from e
    if not isinstance(obj, dict):
        raise MdnexError(p, "expected a JSON object")
    return obj


def read_steps(pq_path: Path) -> pd.DataFrame:
    """The per-step table of one episode (STEPS_SCHEMA columns); unreadable: MdnexError."""
    try:
        return pq.read_table(pq_path).to_pandas()
    except (OSError, pa.ArrowException) as e:
        raise MdnexError(pq_path, f"unreadable Parquet: {e}") from e


def load_episode(out: Path, episode_id: str, *, steps: bool = True) -> EpisodeResult:
    """The stored result of an episode (its steps too unless ``steps=False``); a missing, bad or
    unsupported file is an MdnexError naming it."""
    pq_path, js_path = episode_paths(out, episode_id)
    res = EpisodeResult.from_dict(read_json(js_path), js_path)
    if steps:
        res.steps = read_steps(pq_path)
    return res


def read_result(out: Path, episode_id: str, run_id: dict | None = None) -> EpisodeResult | None:
    """The stored result of an episode, or None when absent, unreadable or from another run
    (the episode is then evaluated again and its files replaced)."""
    pq_path, js_path = episode_paths(out, episode_id)
    if not js_path.exists() or not pq_path.exists():
        return None
    try:
        res = load_episode(out, episode_id, steps=False)
        if run_id is not None and res.run != run_id:
            return None
        res.steps = read_steps(pq_path)
        return res
    except MdnexError:
        return None


def check_run(out: Path, run_id: dict) -> None:
    """Create ``run.json`` or check that the folder belongs to this same run."""
    p = Path(out) / RUN_FILE
    if p.exists():
        try:
            have = json.loads(p.read_text())
        except (OSError, ValueError):
            raise MdnexError(p, "unreadable run record; use a new --out folder") from None
        if have != json.loads(json.dumps(run_id)):
            diff = sorted(k for k in set(have) | set(run_id) if have.get(k) != run_id.get(k))
            raise MdnexError(p, f"the folder holds results of a different run (differs in: {', '.join(diff)}); "
                                "use a new --out folder")
        return
    try:
        Path(out).mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise MdnexError(out, f"cannot create the output folder ({e.strerror})") from None
    write_json_atomic(p, run_id)


_TABLE_FIELDS = ("log_id", "source", "success", "spl", "termination", "termination_step", "path_length_m",
                 "optimal_length_m", "progress_ratio", "stale_share")
"""The ``EpisodeOutcome.to_dict()`` fields that ``episodes.parquet`` repeats (null for open loop)."""


def episodes_table(results) -> pd.DataFrame:
    """One row per episode: the outcome headline, status and fault reason."""
    rows = []
    for r in results:
        d = r.outcome.to_dict() if isinstance(r.outcome, EpisodeOutcome) else {}
        infr = d.get("infractions", [])
        rows.append({
            "episode_id": r.episode_id, "mode": r.mode, "status": r.status, "reason": r.reason,
            **{k: d.get(k) for k in _TABLE_FIELDS}, "queries": int(len(r.steps)),
            "camera_source": d.get("camera_source", "logged"),
            "infractions": [i["name"] for i in infr],
            "infractions_json": json.dumps(infr, default=str),
        })
        means = r.outcome.get("means") if isinstance(r.outcome, dict) else None
        if means:  # open loop: the per-episode metric means
            rows[-1].update({k: v for k, v in means.items() if k != "frames"})
    return pd.DataFrame(rows)


def write_episodes_table(out: Path, results) -> None:
    buf = io.BytesIO()
    pq.write_table(pa.Table.from_pandas(episodes_table(results), preserve_index=False), buf, compression="zstd")
    write_bytes_atomic(Path(out) / EPISODES_TABLE, buf.getvalue())
