"""``mdnex score``: open-loop scoring of a predictions file (schema in docs/submission.md).

A submission is a Parquet table with one row per (episode, frame) of the scored split:
``episode_id`` (string), ``frame_index`` (integer), ``steering`` (front-wheel angle [rad],
left positive), ``speed_norm`` (in [0, 1]) and an optional ``explanation`` (string).
Every problem is reported as one line naming the file and the first offending row.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

import mdnex
from mdnex.constants import Split
from mdnex.errors import MdnexError
from mdnex.eval.config import EvalMode
from mdnex.eval.episodes import select_episode_ids
from mdnex.eval.guard import range_tolerance, steer_valid_abs_rad
from mdnex.eval.openloop import episode_metrics, episode_row
from mdnex.eval.summary import hardware
from mdnex.io.atomic import write_bytes_atomic, write_json_atomic
from mdnex.io.fingerprint import file_sha256
from mdnex.io.jsonsafe import json_safe
from mdnex.io.validate import verify_episode
from mdnex.metrics.openloop import pool_open_loop
from mdnex.metrics.rules import DEFAULT_RULES, load_rules

REQUIRED = {"episode_id": "string", "frame_index": "integer", "steering": "number", "speed_norm": "number"}
FINGERPRINT_KEY = b"mdnex.dataset_fingerprint"
"""Parquet file metadata: the fingerprint of the dataset the predictions were made on."""
OPTIONAL = {"explanation": "string"}


def submission_fingerprint(path: str | Path) -> str | None:
    """The dataset fingerprint a submission file is bound to (None when it carries none)."""
    try:
        meta = pq.read_schema(path).metadata or {}
    except (OSError, pa.ArrowException) as e:
        raise MdnexError(path, f"not a readable Parquet file ({str(e).splitlines()[0]})") from None
    fp = meta.get(FINGERPRINT_KEY)
    return fp.decode() if fp else None


def read_submission(path: str | Path) -> pd.DataFrame:
    """Read and type-check a submission; any problem is a one-line MdnexError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise MdnexError(path, "submission file not found")
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as e:
        raise MdnexError(path, f"not a readable Parquet file ({str(e).splitlines()[0]})") from None
    # a pandas index written by to_parquet() is an artefact, not data
    table = table.select([c for c in table.column_names if not c.startswith("__index_level_")])
    names = set(table.column_names)
    missing = [c for c in REQUIRED if c not in names]
    if missing:
        raise MdnexError(path, f"missing column(s) {', '.join(missing)} (required: {', '.join(REQUIRED)})")
    extra = sorted(names - set(REQUIRED) - set(OPTIONAL))
    if extra:
        raise MdnexError(path, f"unknown column(s) {', '.join(extra)}")
    for col, kind in {**REQUIRED, **{k: v for k, v in OPTIONAL.items() if k in names}}.items():
        t = table.schema.field(col).type
        ok = {"string": pa.types.is_string(t) or pa.types.is_large_string(t),
              "integer": pa.types.is_integer(t),
              "number": pa.types.is_floating(t) or pa.types.is_integer(t)}[kind]
        if not ok:
            raise MdnexError(path, f"column {col!r} must be a {kind}, is {t}")
    df = table.to_pandas()
    for col in ("episode_id", "frame_index"):
        if df[col].isna().any():
            raise MdnexError(path, f"row {int(np.flatnonzero(df[col].isna())[0])}: {col} is null")
    return df


def _first_row(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def validate_submission(df: pd.DataFrame, ds, split: str | None, rules, where: str) -> dict[str, pd.DataFrame]:
    """Check a submission against the dataset split; returns the predictions per episode (by frame)."""
    steering = df["steering"].to_numpy(float)
    speed = df["speed_norm"].to_numpy(float)
    bad = ~np.isfinite(steering) | ~np.isfinite(speed)
    if bad.any():
        i = _first_row(bad)
        raise MdnexError(where, f"row {i} (episode {df['episode_id'].iloc[i]} frame {int(df['frame_index'].iloc[i])}): "
                                f"steering/speed_norm is NaN or infinite")
    tol = range_tolerance(rules)
    bound = steer_valid_abs_rad(rules)
    bad = (speed < -tol) | (speed > 1.0 + tol)
    if bad.any():
        i = _first_row(bad)
        raise MdnexError(where, f"row {i} (episode {df['episode_id'].iloc[i]} frame {int(df['frame_index'].iloc[i])}): "
                                f"speed_norm {speed[i]:.4g} outside [0, 1]")
    bad = np.abs(steering) > bound + tol
    if bad.any():
        i = _first_row(bad)
        raise MdnexError(where, f"row {i} (episode {df['episode_id'].iloc[i]} frame {int(df['frame_index'].iloc[i])}): "
                                f"steering {steering[i]:.4g} rad beyond +-{bound:.4g}")
    dup = df.duplicated(["episode_id", "frame_index"]).to_numpy()
    if dup.any():
        i = _first_row(dup)
        raise MdnexError(where, f"row {i}: duplicate prediction for episode {df['episode_id'].iloc[i]} "
                                f"frame {int(df['frame_index'].iloc[i])}")
    wanted = select_episode_ids(ds, split)
    known = set(ds.episodes["episode_id"])
    sub_ids = pd.unique(df["episode_id"])
    unknown = [e for e in sub_ids if e not in known]
    if unknown:
        raise MdnexError(where, f"{len(unknown)} unknown episode(s), e.g. {unknown[0]!r}")
    outside = [e for e in sub_ids if e not in set(wanted)]
    if outside:
        raise MdnexError(where, f"{len(outside)} episode(s) not in split {split!r}, e.g. {outside[0]!r}")
    missing_eps = sorted(set(wanted) - set(sub_ids))
    if missing_eps:
        raise MdnexError(where, f"{len(missing_eps)} episode(s) of split {split!r} have no predictions, "
                                f"e.g. {missing_eps[0]!r}")
    n_frames = ds.episodes.set_index("episode_id")["n_frames"]
    per: dict[str, pd.DataFrame] = {}
    for eid, g in df.groupby("episode_id", sort=True):
        n = int(n_frames[eid])
        fi = g["frame_index"].to_numpy(np.int64)
        if (fi < 0).any() or (fi >= n).any():
            bad_f = int(fi[(fi < 0) | (fi >= n)][0])
            raise MdnexError(where, f"episode {eid}: frame_index {bad_f} outside 0..{n - 1}")
        if len(fi) != n:
            have = np.zeros(n, bool)
            have[fi] = True
            raise MdnexError(where, f"episode {eid}: {n - len(fi)} missing frame(s), first missing frame "
                                    f"{int(np.flatnonzero(~have)[0])} (every frame 0..{n - 1} is required)")
        per[str(eid)] = g.sort_values("frame_index").reset_index(drop=True)
    return per


def score_submission(dataset: str | Path, submission: str | Path, out: str | Path,
                     split: str | None = Split.TEST.value, rules: str = DEFAULT_RULES) -> dict:
    """Validate and score a submission; writes ``out/summary.json`` and ``out/per_episode.parquet``."""
    rules_obj = load_rules(rules)
    ds = mdnex.open_dataset(dataset)
    df = read_submission(submission)
    bound = submission_fingerprint(submission)
    if bound is None:
        raise MdnexError(submission, "carries no dataset fingerprint (Parquet metadata "
                                     f"{FINGERPRINT_KEY.decode()!r}); write it with "
                                     "mdnex.eval.submission.write_submission")
    if bound != ds.fingerprint:
        raise MdnexError(submission, f"was made on dataset {bound[:12]}, not on {dataset} ({ds.fingerprint[:12]})")
    per = validate_submission(df, ds, split, rules_obj, str(submission))
    recs, rows = [], []
    for eid, pred in per.items():
        ep = ds.episode(eid)
        verify_episode(ds, ep.meta)  # integrity at use: never score against a tampered episode
        rec = episode_metrics(ep, pred["steering"].to_numpy(float), pred["speed_norm"].to_numpy(float), rules_obj)
        recs.append(rec)
        rows.append(episode_row(eid, rec, rules_obj))
    has_expl = "explanation" in df.columns
    summary = json_safe({
        "mode": EvalMode.OPEN_LOOP, "split": split, "episodes": len(per),
        "open_loop": pool_open_loop(recs, rules_obj),
        "explanations": {"rows": int(len(df)),
                         "with_explanation": int(df["explanation"].notna().sum()) if has_expl else 0},
        "rules_version": rules_obj.version, "rules_hash": rules_obj.hash, "dataset_fingerprint": ds.fingerprint,
        "model": {"name": "submission", "submission": str(Path(submission).name),
                  "submission_sha256": file_sha256(submission)},
        "package_version": mdnex.__version__, "hardware": hardware(),
    })
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise MdnexError(out, f"cannot create the output folder ({e.strerror})") from None

    buf = io.BytesIO()
    pq.write_table(pa.Table.from_pandas(pd.DataFrame(rows), preserve_index=False), buf, compression="zstd")
    write_bytes_atomic(out / "per_episode.parquet", buf.getvalue())
    write_json_atomic(out / "summary.json", summary)
    return summary


def write_submission(path: str | Path, predictions: pd.DataFrame, dataset_fingerprint: str) -> None:
    """Write predictions (episode_id, frame_index, steering, speed_norm[, explanation]) in the schema,
    bound to the dataset they were made on (its fingerprint, ``mdnex.open_dataset(DS).fingerprint``)."""
    cols = list(REQUIRED) + [c for c in OPTIONAL if c in predictions.columns]
    fields = [("episode_id", pa.string()), ("frame_index", pa.int32()), ("steering", pa.float64()),
              ("speed_norm", pa.float64())]
    if "explanation" in cols:
        fields.append(("explanation", pa.string()))
    schema = pa.schema(fields,
                       metadata={FINGERPRINT_KEY: str(dataset_fingerprint).encode()})
    pq.write_table(pa.Table.from_pandas(predictions[cols], schema=schema, preserve_index=False), path)
