"""``mdnex reproduce``: synth (or real data) -> convert -> subset -> evaluate -> tables -> report."""

from __future__ import annotations

from pathlib import Path

import click

from mdnex.cli import main
from mdnex.cli.options import (
    jobs_option,
    min_test_episodes_option,
    out_option,
    quiet_option,
    seed_option,
    workers_option,
)
from mdnex.sim.reactive import AGENT_MODES


@main.command("reproduce")
@click.option("--data", "data", multiple=True, type=click.Path(exists=True, path_type=Path),
              help="Real nuScenes dataroot(s) and/or Waymo file folders; default: the embedded synth world.")
@out_option(help="Work and output folder (a rerun resumes it).", default=Path("mdnex-reproduce"), file_okay=False,
            path_type=Path)
@click.option("--models", default=None,
              help="Comma-separated model names to evaluate [default: every bundled model "
                   "(mdnex.plugin.BUILTIN_MODELS)].")
@click.option("--agents", default=",".join(AGENT_MODES), show_default=True,
              help="Comma-separated agent modes; each model is evaluated once per mode (mdnex evaluate --agents).")
@click.option("--scenes", type=click.IntRange(min=1), default=None, help="Scenes per format for mdnex synth.")
@click.option("--bddx-clips", type=click.IntRange(min=0), default=None,
              help="BDD-X clips of the synth world [default: as many as --scenes; 0: no BDD-X].")
@seed_option(help="Synth seed.")
@min_test_episodes_option(help="Test-split floor for the preset subset [default: 50 for synth, 1 with --data].",
                          default=None)
@click.option("--checkpoint", "checkpoints", multiple=True, metavar="MODEL=PATH",
              help="Evaluate MODEL from this checkpoint (repeatable), e.g. xyz-drive=ckpt.safetensors.")
@workers_option(help="Workers inside each convert / evaluate stage.")
@jobs_option(help="Independent stages run at once (converters; evaluations of different models).")
@quiet_option(help="No progress bars (stage lines still print).")
def reproduce_cmd(data, out, models, agents, scenes, bddx_clips, seed, min_test_episodes, checkpoints, workers, jobs,
                  quiet) -> None:
    """Run the MD-NEX Outdoor-Driving main job end to end; finished stages are reused on rerun."""
    from mdnex.io.outputs import check_output_folder
    from mdnex.leaderboard.reproduce import DEFAULT_MIN_TEST_EPISODES, DEFAULT_MODELS, ReproduceConfig, reproduce

    check_output_folder(out, "reproduce", list(data))

    names = DEFAULT_MODELS if models is None else tuple(m.strip() for m in models.split(",") if m.strip())
    modes = tuple(a.strip() for a in agents.split(",") if a.strip())
    if min_test_episodes is None:
        min_test_episodes = 1 if data else DEFAULT_MIN_TEST_EPISODES
    pairs = []
    for c in checkpoints:
        model, sep, path = c.partition("=")
        if not sep or not model or not path:
            raise click.BadParameter(f"expected MODEL=PATH, got {c!r}", param_hint="--checkpoint")
        if not Path(path).exists():
            raise click.BadParameter(f"no such checkpoint {path!r}", param_hint="--checkpoint")
        pairs.append((model.strip(), path))
    try:
        cfg = ReproduceConfig(out=out, data=tuple(data), models=names, agents=modes, quiet=quiet, scenes=scenes,
                              bddx_clips=bddx_clips, seed=seed, min_test_episodes=min_test_episodes, workers=workers,
                              jobs=jobs, checkpoints=tuple(pairs))
    except ValueError as e:
        raise click.UsageError(str(e)) from None
    reproduce(cfg, echo=lambda s: click.echo(s, err=False))
