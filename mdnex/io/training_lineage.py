"""What a checkpoint was trained on, and whether an evaluation overlaps it.

A training run records :func:`training_lineage` in its checkpoint sidecar: the dataset
fingerprint, the split-assignment hash, the training episode ids and their logs
(``log_id``, the grouping key that never spans two splits). :func:`train_overlap` names the
episodes of an evaluation that share an episode id or a log with the training set: windows
of one log overlap in time, so a log seen in training is seen, whatever the window.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Mapping

LINEAGE_KEYS = ("dataset_fingerprint", "split_assignment_sha256", "train_episode_ids",
                "train_episode_ids_sha256", "train_log_ids", "explanations_from")
"""Keys a checkpoint sidecar carries (see docs/training.md); ``explanations_from`` (None unless
trained with ``--explanations-from``): :func:`explanation_lineage` of the explanation data, plus
its ``dataset`` path, ``split`` and ``samples`` count (docs/bddx.md)."""


def ids_digest(ids: Iterable[str]) -> str:
    """sha256 over the sorted ids, one per line."""
    h = hashlib.sha256()
    for i in sorted(ids):
        h.update(f"{i}\n".encode())
    return h.hexdigest()


def training_lineage(ds, episode_ids: Iterable[str]) -> dict:
    """The lineage block of a training run on ``episode_ids`` of dataset ``ds``."""
    ids = sorted(episode_ids)
    eps = ds.episodes.set_index("episode_id")
    logs = sorted(set(eps.loc[ids, "log_id"].astype(str))) if ids else []
    return {"dataset_fingerprint": ds.fingerprint,
            "split_assignment_sha256": ds.manifest.get("split_assignment_sha256"),
            "train_episode_ids": ids, "train_episode_ids_sha256": ids_digest(ids), "train_log_ids": logs}


def explanation_lineage(ds, episode_ids: Iterable[str]) -> dict:
    """The ``explanations_from`` block: :func:`training_lineage` of the explanation-only episodes."""
    return training_lineage(ds, episode_ids)


def train_overlap(lineage: Mapping | None, ds, episode_ids: Iterable[str]) -> list[str]:
    """Episodes of ``episode_ids`` (in ``ds``) whose id or log is in the training set of ``lineage``.

    The explanation-only episodes of ``explanations_from`` count as training episodes too. A lineage
    without training ids (an old checkpoint, a rule-based model) overlaps nothing."""
    blocks = [b for b in (lineage, (lineage or {}).get("explanations_from")) if b and b.get("train_episode_ids")]
    if not blocks:
        return []
    seen_eps = {e for b in blocks for e in b["train_episode_ids"]}
    seen_logs = {g for b in blocks for g in (b.get("train_log_ids") or ())}
    eps = ds.episodes.set_index("episode_id")
    return sorted(e for e in episode_ids if e in seen_eps or str(eps.at[e, "log_id"]) in seen_logs)
