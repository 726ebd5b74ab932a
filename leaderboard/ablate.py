"""``mdnex ablate``: train and evaluate the XYZ-Drive Table 1 ablations on the tiny config.

For each ablation id (``Full`` plus the ids of ``mdnex.models.xyz_drive.ABLATIONS``): the
training ``mdnex train DS --model xyz-drive --config tiny [--ablation ID]`` runs (:func:`run_train`),
then a closed-loop evaluation of that checkpoint on the test split
(:func:`mdnex.leaderboard.reproduce.run_evaluate`). Every run is a resumable stage
(see :mod:`mdnex.leaderboard.stages`); the result folders get an ``ablation.json``
sidecar, and Table 1 is written with measured SR / SPL / delta SR beside the reported values.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from mdnex.constants import Split
from mdnex.errors import MdnexError
from mdnex.eval.config import EvalConfig, EvalMode
from mdnex.io.atomic import write_bytes_atomic, write_json_atomic
from mdnex.leaderboard.reported import load_reported
from mdnex.leaderboard.reproduce import config_fields, config_from, eval_dir
from mdnex.leaderboard.results import load_results
from mdnex.leaderboard.stages import Stage, StageRecord, run_pipeline
from mdnex.leaderboard.tables import ablation_table, render
from mdnex.metrics.rules import DEFAULT_RULES
from mdnex.models.xyz_drive import ABLATIONS
from mdnex.models.xyz_drive.config import apply_ablation, get_config

FULL = "Full"
MODEL = "xyz-drive"
CONFIG = "tiny"
QUICK_STEPS = 8
QUICK_EVAL_LIMIT = 4
QUICK_FRAME_STRIDE = 40
DEFAULT_STEPS = 300


@dataclass(frozen=True)
class AblateConfig:
    """``steps``: training steps per run; ``eval_limit``: cap on test episodes (None = all)."""

    dataset: Path
    out: Path
    ids: tuple[str, ...]
    steps: int
    eval_limit: int | None = None
    quiet: bool = False
    workers: int = 1
    jobs: int = 1
    frame_stride: int = 1
    """Train on every n-th frame (``--quick`` thins the samples to start training sooner)."""

    def __post_init__(self) -> None:
        if not self.ids:
            raise ValueError("AblateConfig: no ablation ids")
        if self.steps < 1 or self.frame_stride < 1 or (self.eval_limit is not None and self.eval_limit < 1):
            raise ValueError("AblateConfig: steps, frame_stride and eval_limit must be >= 1")


def registry() -> dict[str, object]:
    """The model's ablation registry {id: entry} (``Full`` is the unmodified config)."""
    return dict(ABLATIONS)


def resolve_ids(only: tuple[str, ...] | None) -> tuple[str, ...]:
    """Ablation ids in Table 1 order; ``only`` picks some (case-insensitive)."""
    reg = registry()
    known = {FULL.lower(): FULL, **{str(k).lower(): str(k) for k in reg}}
    order = [r.id for r in load_reported("ablations")]
    ids = [i for i in order if i.lower() in known] + sorted(set(known.values()) - set(order), key=str.lower)
    if FULL not in ids:
        ids.insert(0, FULL)
    if not only:
        return tuple(ids)
    picked = []
    for o in only:
        if o.lower() not in known:
            raise MdnexError("ablate", f"unknown ablation id {o!r}; known: {', '.join(ids)}")
        picked.append(known[o.lower()])
    if FULL not in picked:  # delta SR needs the full model on the same episodes
        picked.insert(0, FULL)
    return tuple(dict.fromkeys(picked))


def _label(aid: str) -> str:
    if aid == FULL:
        return "full model"
    entry = registry().get(aid)
    for attr in ("label", "description"):
        v = getattr(entry, attr, None) or (entry.get(attr) if isinstance(entry, dict) else None)
        if v:
            return str(v)
    return aid


def run_train(dataset: str, out: str, ablation: str | None, options: dict, quiet: bool) -> None:
    """Train the tiny XYZ-Drive config (with ``ablation``) into the checkpoint file ``out``, as
    ``mdnex train`` does."""
    from mdnex.train import TrainOptions, train  # torch loads only when an ablation trains

    if Path(dataset).resolve() in Path(out).resolve().parents:
        raise MdnexError(out, f"lies inside the dataset {dataset}; write the checkpoint elsewhere")
    train(dataset, apply_ablation(get_config(CONFIG), ablation), out, config_from(TrainOptions, options),
          command="mdnex ablate", log=(lambda m: None) if quiet else (lambda m: print(m, file=sys.stderr)))


def plan(cfg: AblateConfig) -> list[Stage]:
    from mdnex.train import TrainOptions

    # mdnex train's defaults: one CPU thread (the tiny model gains nothing from more)
    options = config_fields(TrainOptions(max_steps=cfg.steps, frame_stride=cfg.frame_stride, threads=1))
    evaluation = config_fields(EvalConfig(split=Split.TEST.value, mode=EvalMode.CLOSED_LOOP, workers=cfg.workers,
                                          limit=cfg.eval_limit, quiet=cfg.quiet))
    stages = []
    for aid in cfg.ids:
        slug = aid.lower()
        ckpt = f"checkpoints/{slug}.safetensors"
        stages.append(Stage(f"train-{slug}", f"{__name__}:run_train",
                            {"dataset": str(cfg.dataset), "out": str(cfg.out / ckpt),
                             "ablation": None if aid == FULL else aid, "options": options, "quiet": cfg.quiet},
                            outputs=(ckpt,)))
        res = f"{eval_dir(DEFAULT_RULES)}/{slug}"
        stages.append(Stage(f"evaluate-{slug}", "mdnex.leaderboard.reproduce:run_evaluate",
                            {"dataset": str(cfg.dataset), "model": MODEL, "checkpoint": str(cfg.out / ckpt),
                             "out": str(cfg.out / res), "config": evaluation},
                            outputs=(f"{res}/summary.json",), after=(f"train-{slug}",)))
    return stages


def write_table(cfg: AblateConfig) -> list:
    """Tag each result with its ablation id and write ``table1.{md,csv,json,tex}``."""
    dirs = []
    for aid in cfg.ids:
        d = cfg.out / eval_dir(DEFAULT_RULES) / aid.lower()
        if (d / "summary.json").exists():
            write_json_atomic(d / "ablation.json", {"id": aid, "label": _label(aid), "config": CONFIG,
                                                    "train_steps": cfg.steps})
            dirs.append(d)
    if not dirs:
        raise MdnexError(cfg.out, "no ablation results to tabulate")
    tables = ablation_table(load_results(dirs))
    for fmt, ext in (("md", "md"), ("csv", "csv"), ("json", "json"), ("latex", "tex"), ("html", "html")):
        write_bytes_atomic(cfg.out / f"table1.{ext}", render(tables, fmt).encode())
    return tables


def ablate(cfg: AblateConfig, echo=print) -> list[StageRecord]:
    """Run (or resume) every train + evaluate pair, then write and print Table 1."""
    stages = plan(cfg)
    write_json_atomic(cfg.out / "ablate.json", manifest(cfg))
    records = run_pipeline(stages, cfg.out, quiet=cfg.quiet, echo=echo, jobs=cfg.jobs)
    write_table(cfg)
    echo((cfg.out / "table1.md").read_text())
    return records


def manifest(cfg: AblateConfig) -> dict:
    return {"dataset": str(cfg.dataset), "ids": list(cfg.ids), "config": CONFIG, "train_steps": cfg.steps,
            "frame_stride": cfg.frame_stride, "eval_limit": cfg.eval_limit}
