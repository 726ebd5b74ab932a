"""Explanation supervision from BDD-X episodes: ``mdnex train DS --explanations-from BDDX_DS``.

BDD-X clips carry human explanations (action + justification with time spans) but no map. Their
samples train the explanation head only: each training step draws a second batch from them
(half the batch size, its own seeded stream ``[seed, step, EXPLAIN_STREAM]``, so a resumed run
sees the same batches) and adds ``w_explain`` times its explanation token loss to the step's
loss. Their action labels are not used: without a map their BEV input is the all-zero "no map"
crop, a state the planner never meets in the closed loop, and their labels come from about 1 Hz
GPS fixes. The route input is the stored logged-path waypoint (their ``goal`` columns), whatever
``--route-inputs`` says (the navigation route needs a map).

Only frames an explanation covers become samples (no templated rationales); the episodes are the
map-less ones with explanations in the ``train`` split of BDDX_DS (:data:`EXPLAIN_SPLIT`, whatever
``--split`` picks in DS: the BDD-X test split stays held out for explanation scoring). The
checkpoint sidecar records them under ``explanations_from``
(:func:`mdnex.io.training_lineage.explanation_lineage`); the evaluator counts them as training
episodes when it checks for train/test overlap.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import torch

import mdnex
from mdnex import constants as C
from mdnex.errors import MdnexError
from mdnex.eval.episodes import has_map_of
from mdnex.io.training_lineage import explanation_lineage
from mdnex.models.xyz_drive.tokenizer import encode_batch
from mdnex.train import losses as L
from mdnex.train.data import SampleSet, SampleSpec, build_samples

EXPLAIN_SPLIT = C.Split.TRAIN.value
"""The split of the explanation dataset whose episodes are trained on."""
EXPLAIN_STREAM = 7
"""Third seed word of the explanation batches' random stream."""


def explanation_episode_ids(ds, split: str | None) -> list[str]:
    """Sorted ids of ``split``'s episodes that have explanations and no map (BDD-X clips)."""
    df = ds.episodes
    ids = sorted(df.loc[df["split"] == split, "episode_id"] if split else df["episode_id"])
    rows = df.set_index("episode_id")
    with_text = [e for e in ids if bool(rows.at[e, "has_explanations"])] if "has_explanations" in rows else []
    return [e for e in with_text if not has_map_of(ds.episode(e))]


def explanation_samples(dataset: str | os.PathLike, spec: SampleSpec, split: str | None = EXPLAIN_SPLIT,
                        log=lambda m: None) -> tuple[SampleSet, dict]:
    """The explanation samples of ``dataset`` (frames covered by a reference explanation, zero BEV,
    no smoothness pairs) and their lineage block."""
    ds = mdnex.open_dataset(dataset)
    ids = explanation_episode_ids(ds, split)
    if not ids:
        raise MdnexError(dataset, f"no map-less episodes with explanations in split {split or 'all'!r} "
                                  "(--explanations-from takes a converted BDD-X dataset)")
    xspec = dataclasses.replace(spec, auto_rationales=False, recovery=False, navigation=None)
    full = build_samples(ds, ids, xspec)
    keep = np.nonzero(full.has_reference)[0]
    if not len(keep):
        raise MdnexError(dataset, f"no frame of its {len(ids)} explanation episodes is covered by an explanation")
    arrays = {k: v[keep] for k, v in full.a.items()}
    arrays["next"] = np.full(len(keep), -1, np.int64)      # no smoothness pairs: explanation loss only
    if arrays["bev_words"].any():
        raise MdnexError(dataset, "a map-less episode has stored BEV crops")
    samples = SampleSet(arrays, [full.texts[i] for i in keep], full.has_reference[keep], full.episode_ids, xspec)
    used = sorted({full.episode_ids[i] for i in np.unique(arrays["episode"])})
    log(f"{len(samples)} explanation samples from {len(used)} episodes of {dataset}")
    return samples, {"dataset": str(dataset), "split": split, "samples": len(samples),
                     **explanation_lineage(ds, used)}


def explanation_batch_size(batch_size: int) -> int:
    """Samples per step from the explanation set: half the batch (at least 2)."""
    return max(2, batch_size // 2)


def explanation_step(model, samples: SampleSet, seed: int, step: int, batch_size: int) -> tuple[torch.Tensor, dict]:
    """``w_explain`` times the explanation token loss of one explanation batch, and its stats."""
    c = model.config
    rng = np.random.default_rng([seed, step, EXPLAIN_STREAM])
    n = explanation_batch_size(batch_size)
    idx = rng.choice(len(samples), size=n, replace=len(samples) < n)
    batch = samples.batch(idx)
    ids, mask = encode_batch(model.tokenizer, [samples.texts[i] for i in idx], c.explanation_max_tokens,
                             add_eos=True)
    ids_t, mask_t = torch.from_numpy(ids), torch.from_numpy(mask)
    out = model(batch, ids_t)
    loss = L.explain_loss(out["expl_logits"], ids_t, mask_t)
    return c.w_explain * loss, {"explain_bddx": float(loss.detach())}


def check_config(config) -> None:
    """Explanation supervision needs an explanation loss weight."""
    if not config.w_explain > 0:
        raise MdnexError("--explanations-from", f"the config's explanation loss weight is {config.w_explain}; "
                                                "explanation samples would train nothing")


def check_resume(side: dict, block: dict | None, where) -> None:
    """A resume state must have been made with the same explanation dataset (or none)."""
    had = (side.get("explanations_from") or {}).get("dataset_fingerprint")
    now = (block or {}).get("dataset_fingerprint")
    if had != now:
        raise MdnexError(where, "resume state was made with other --explanations-from data; remove it or change --out")
