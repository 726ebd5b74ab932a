"""``mdnex ablate``: the XYZ-Drive Table 1 ablation suite on the tiny configuration."""

from __future__ import annotations

from pathlib import Path

import click

from mdnex.cli import main
from mdnex.cli.options import frame_stride_option, jobs_option, limit_option, out_option, quiet_option, workers_option


@main.command("ablate")
@click.argument("dataset", type=click.Path(exists=True, file_okay=False, path_type=Path))
@out_option(help="Checkpoints, evaluations and table1.* go here (a rerun resumes).", file_okay=False,
            path_type=Path)
@click.option("--quick", is_flag=True,
              help="A few-minute version: 8 training steps on every 40th frame, 4 test episodes.")
@click.option("--only", multiple=True, help="Ablation id(s) to run (Full is always added); repeatable.")
@click.option("--steps", type=click.IntRange(min=1), default=None,
              help="Training steps per ablation [default: 300, or 8 with --quick].")
@limit_option(help="Evaluate at most this many test episodes [default: all, or 12 with --quick].")
@frame_stride_option(help="Train on every n-th query frame [default: 1, or 40 with --quick].", default=None)
@workers_option()
@jobs_option(help="Trainings / evaluations run at once (each ~1 GB).")
@quiet_option()
def ablate_cmd(dataset, out, quick, only, steps, limit, frame_stride, workers, jobs, quiet) -> None:
    """Train + evaluate each ablation; writes Table 1 (measured beside reported) to OUT/table1.*."""
    from mdnex.leaderboard.ablate import (
        DEFAULT_STEPS,
        QUICK_EVAL_LIMIT,
        QUICK_FRAME_STRIDE,
        QUICK_STEPS,
        AblateConfig,
        ablate,
        resolve_ids,
    )

    only_ids = tuple(i for o in only for i in o.split(",") if i.strip())
    cfg = AblateConfig(dataset=dataset, out=out, ids=resolve_ids(only_ids),
                       steps=steps or (QUICK_STEPS if quick else DEFAULT_STEPS),
                       eval_limit=limit or (QUICK_EVAL_LIMIT if quick else None), quiet=quiet, workers=workers,
                       jobs=jobs, frame_stride=frame_stride or (QUICK_FRAME_STRIDE if quick else 1))
    ablate(cfg, echo=click.echo)
