"""Per-episode result records and the results folder layout (atomic, resumable).

Layout of an evaluation output folder::

    DIR/
      run.json                   identity of the run: model id + config hash, rules hash,
                                 dataset fingerprint, mode (a rerun must match it)
      summary.json               aggregate metrics + provenance (rewritten at the end)
      episodes.parquet           one row per episode: outcome headline (success, spl, termination,
                                 infractions), status and fault reason (for tables and paired tests)
      episodes/<id>.parquet      one row per query step: trajectory, action, explanation, latency;
                                 schema metadata ``mdnex.result``: the outcome and its infractions
      episodes/<id>.json         outcome (lossless), infractions, status, failure reason
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from mdnex.errors import MdnexError
from mdnex.eval import codec
from mdnex.io.atomic import write_bytes_atomic, write_json_atomic
from mdnex.paths import check_id

RUN_FILE = "run.json"
SUMMARY_FILE = "summary.json"
EPISODES_DIR = "episodes"
RESULT_VERSION = 1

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


@dataclass
class EpisodeResult:
    """Everything recorded for one evaluated episode.

    ``outcome`` is the simulator's EpisodeOutcome (closed loop) or an open-loop record
    (dict); ``steps`` is a STEPS_SCHEMA table; ``record`` holds JSON-able extras.
    """

    episode_id: str
    mode: str
    outcome: Any
    steps: pd.DataFrame
    status: str = "ok"                    # ok | failed (plugin fault) | error (harness could not run it)
    reason: str | None = None
    record: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_id(self.episode_id)
        if self.status not in ("ok", "failed", "error"):
            raise ValueError(f"EpisodeResult.status {self.status!r}")


def steps_table(df: pd.DataFrame) -> pa.Table:
    from mdnex.format.schema import conform

    return conform(df, STEPS_SCHEMA, "evaluation steps")


def _paths(out: Path, episode_id: str) -> tuple[Path, Path]:
    d = Path(out) / EPISODES_DIR
    check_id(episode_id)
    return d / f"{episode_id}.parquet", d / f"{episode_id}.json"


def write_result(out: Path, res: EpisodeResult, run_id: dict) -> None:
    """Write one episode's Parquet then its JSON (the JSON's presence marks the episode done)."""
    pq_path, js_path = _paths(out, res.episode_id)
    buf = io.BytesIO()
    table = steps_table(res.steps)
    head = {"episode_id": res.episode_id, "mode": res.mode, "status": res.status, "reason": res.reason,
            "outcome": outcome_summary(res.outcome)}
    # the outcome and its infractions travel inside the Parquet too, so the file stands alone
    table = table.replace_schema_metadata({b"mdnex.result": json.dumps(head, default=str).encode()})
    pq.write_table(table, buf, compression="zstd")
    # atomic rename without fsync: the JSON (fsynced) marks the episode done, and a Parquet lost
    # to a crash makes read_result() treat the episode as not done
    write_bytes_atomic(pq_path, buf.getvalue(), fsync=False)
    write_json_atomic(js_path, {
        "result_version": RESULT_VERSION, "episode_id": res.episode_id, "mode": res.mode,
        "status": res.status, "reason": res.reason, "run": run_id,
        "summary": outcome_summary(res.outcome), "record": codec.encode(res.record),
        "outcome": codec.encode(res.outcome),
    })


def outcome_summary(outcome: Any) -> dict:
    """Human-readable headline fields of an outcome (its ``to_dict()`` when it has one)."""
    if outcome is None:
        return {}
    if callable(getattr(outcome, "to_dict", None)):
        return codec.encode(outcome.to_dict())
    if isinstance(outcome, dict):
        return {k: codec.encode(v) for k, v in outcome.items() if not isinstance(v, np.ndarray)
                and k not in ("metrics", "means")}
    return {}


def read_result(out: Path, episode_id: str, run_id: dict | None = None) -> EpisodeResult | None:
    """The stored result of an episode, or None when absent, unreadable or from another run
    (the episode is then evaluated again and its files replaced)."""
    pq_path, js_path = _paths(out, episode_id)
    if not js_path.exists() or not pq_path.exists():
        return None
    try:
        data = json.loads(js_path.read_text())
        if data.get("result_version") != RESULT_VERSION:
            return None
        if run_id is not None and data.get("run") != run_id:
            return None
        steps = pq.read_table(pq_path).to_pandas()
        return EpisodeResult(episode_id=data["episode_id"], mode=data["mode"], outcome=codec.decode(data["outcome"]),
                             steps=steps, status=data["status"], reason=data.get("reason"),
                             record=codec.decode(data.get("record") or {}))
    except (OSError, ValueError, KeyError, TypeError, AttributeError, MdnexError, pa.ArrowException):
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


def episodes_table(results) -> pd.DataFrame:
    """One row per episode: the outcome headline, status and fault reason."""
    rows = []
    for r in results:
        d = outcome_summary(r.outcome)
        infr = d.get("infractions") or []
        rows.append({
            "episode_id": r.episode_id, "mode": r.mode, "status": r.status, "reason": r.reason,
            "log_id": d.get("log_id"), "source": d.get("source"),
            "success": d.get("success"), "spl": d.get("spl"), "termination": d.get("termination"),
            "termination_step": d.get("termination_step"), "path_length_m": d.get("path_length_m"),
            "optimal_length_m": d.get("optimal_length_m"), "progress_ratio": d.get("progress_ratio"),
            "stale_share": d.get("stale_share"), "queries": int(len(r.steps)),
            "camera_source": d.get("camera_source") or "logged",
            "infractions": [i["name"] if isinstance(i, dict) else str(i) for i in infr],
            "infractions_json": json.dumps(infr, default=str),
        })
        means = r.outcome.get("means") if isinstance(r.outcome, dict) else None
        if means:  # open loop: the per-episode metric means
            rows[-1].update({k: v for k, v in means.items() if k != "frames"})
    return pd.DataFrame(rows)


def write_episodes_table(out: Path, results) -> None:
    buf = io.BytesIO()
    pq.write_table(pa.Table.from_pandas(episodes_table(results), preserve_index=False), buf, compression="zstd")
    write_bytes_atomic(Path(out) / "episodes.parquet", buf.getvalue())
