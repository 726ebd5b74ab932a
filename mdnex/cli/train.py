"""``mdnex train``: train the bundled XYZ-Drive model on an MD-NEX dataset."""

from __future__ import annotations

from pathlib import Path

import click

from mdnex.cli import main
from mdnex.cli.options import (
    batch_size_option,
    command_line,
    frame_stride_option,
    out_option,
    quiet_option,
    seed_option,
    split_option,
)
from mdnex.constants import Split
from mdnex.errors import MdnexError


@main.command("train")
@click.argument("dataset", type=click.Path(file_okay=False))
@click.option("--model", "model_name", default="xyz-drive", show_default=True,
              help="Model to train: xyz-drive, or physnav-dg (its semantic branch, the camera-cue model).")
@click.option("--config", "config_name", default="tiny", show_default=True, help="XYZ-Drive config: tiny | paper.")
@click.option("--ablation", default=None, help="Table 1 ablation id (A1 ... G2).")
@click.option("--epochs", type=float, default=1.0, show_default=True, help="Passes over the training samples.")
@click.option("--max-steps", type=int, default=None, help="Stop after this many optimiser steps (wins over --epochs).")
@batch_size_option(default=16)
@click.option("--lr", type=float, default=1e-3, show_default=True)
@split_option(default=Split.TRAIN.value, help="Episodes of this split; 'all' for every episode.")
@frame_stride_option(help="Use every n-th query frame.")
@seed_option()
@click.option("--route-inputs", type=click.Choice(["logged", "navigation"]), default="logged", show_default=True,
              help="Route inputs to train on: the stored logged-path ones (consistent with the expert labels) "
                   "or the rules' navigation route (what the closed loop gives).")
@click.option("--explanations-from", "explanations_from", type=click.Path(exists=True, file_okay=False), default=None,
              help="A converted BDD-X dataset: its map-less train-split episodes add samples trained on "
                   "the explanation loss only, with the all-zero 'no map' BEV (docs/bddx.md).")
@click.option("--threads", type=int, default=1, show_default=True,
              help="torch CPU threads (the tiny model gains nothing from more; busy CPUs make them slower).")
@click.option("--save-every", type=int, default=100, show_default=True, help="Resume-state interval [steps].")
@click.option("--no-resume", is_flag=True, help="Start over even if a resume state exists.")
@click.option("--init-checkpoint", type=click.Path(exists=True), default=None,
              help="Start from these weights (same --config and --seed) instead of a fresh initialisation.")
@click.option("--dagger-rounds", type=click.IntRange(min=0), default=0, show_default=True,
              help="On-policy data aggregation rounds: roll the policy out in closed loop on training episodes, "
                   "label the visited states with the teacher, fine-tune on logged + on-policy samples "
                   "(each round runs --max-steps/--epochs; without --init-checkpoint round 0 trains by "
                   "behaviour cloning first).")
@click.option("--dagger-episodes", type=click.IntRange(min=1), default=None,
              help="Training episodes rolled out per DAgger round (a seeded choice; default: all).")
@click.option("--dagger-query-stride", type=click.IntRange(min=1), default=1, show_default=True,
              help="Record every n-th query of a DAgger rollout as a sample.")
@click.option("--dagger-beta", type=click.FloatRange(0.0, 1.0), default=0.0, show_default=True,
              help="Probability per query that the teacher's action, not the student's, drives the rollout.")
@click.option("--dagger-teacher", default="pdm-planner", show_default=True,
              help="Model whose actions label the on-policy states.")
@click.option("--dagger-goal-margin", type=click.FloatRange(min=0.0), default=5.0, show_default=True,
              help="Do not record DAgger states within the teacher's braking distance of the goal plus this "
                   "many metres (the teacher brakes to rest there; the rules end an episode in the goal band).")
@click.option("--dagger-keep-goal-ramp", is_flag=True, help="Record those states too.")
@out_option(help="Checkpoint file (*.safetensors) or folder.")
@quiet_option(help="No progress lines.")
def train_cmd(dataset, model_name, config_name, ablation, epochs, max_steps, batch_size, lr, split, frame_stride,
              seed, route_inputs, explanations_from, threads, save_every, no_resume, init_checkpoint, dagger_rounds,
              dagger_episodes, dagger_query_stride, dagger_beta, dagger_teacher, dagger_goal_margin,
              dagger_keep_goal_ramp, out, quiet) -> None:
    """Train XYZ-Drive on DATASET and write the checkpoint OUT (+ .json, .loss.png, .train.safetensors)."""
    if model_name == "physnav-dg" and explanations_from:
        raise MdnexError("--explanations-from", "trains the XYZ-Drive explanation head; physnav-dg has none")
    if model_name == "physnav-dg":
        return _train_physnav_cues(dataset, out, split, frame_stride, max_steps, batch_size, lr, seed, threads, quiet)
    if model_name != "xyz-drive":
        raise MdnexError(model_name, "only xyz-drive and physnav-dg (its camera-cue model) can be trained by "
                                     "mdnex train")
    from mdnex.io.outputs import check_output_folder
    from mdnex.models.xyz_drive.config import apply_ablation, get_config
    from mdnex.train import TrainOptions, train

    if not str(out).endswith(".safetensors"):  # a checkpoint folder: never someone else's, never the dataset
        check_output_folder(out, "checkpoint", [dataset] + ([explanations_from] if explanations_from else []))
    elif Path(dataset).resolve() in Path(out).resolve().parents:
        raise MdnexError(out, f"lies inside the dataset {dataset}; write the checkpoint elsewhere")
    config = apply_ablation(get_config(config_name), ablation).replace(seed=seed)
    try:
        options = TrainOptions(epochs=epochs, max_steps=max_steps, batch_size=batch_size, lr=lr,
                               split=None if split == "all" else split, frame_stride=frame_stride,
                               save_every=save_every, threads=threads, route_inputs=route_inputs,
                               explanations_from=explanations_from)
    except ValueError as e:
        raise MdnexError("mdnex train", str(e)) from None
    command = command_line()
    log = (lambda m: None) if quiet else (lambda m: click.echo(m, err=True))
    if dagger_rounds:
        from mdnex.train.dagger import DaggerOptions, train_dagger

        try:
            dagger = DaggerOptions(rounds=dagger_rounds, episodes=dagger_episodes, query_stride=dagger_query_stride,
                                   beta=dagger_beta, teacher=dagger_teacher,
                                   goal_ramp_margin_m=None if dagger_keep_goal_ramp else dagger_goal_margin)
        except ValueError as e:
            raise MdnexError("mdnex train", str(e)) from None
        side = train_dagger(dataset, config, out, options, dagger, init_checkpoint=init_checkpoint,
                            resume=not no_resume, command=command, log=log)
    else:
        side = train(dataset, config, out, options, resume=not no_resume, command=command, log=log,
                     init_checkpoint=init_checkpoint)
    fin = side.get("final") or {}
    click.echo(f"wrote {out}: {side['steps']} steps, final loss {fin.get('total', float('nan')):.4f} "
               f"(act {fin.get('act', float('nan')):.4f})")


def _train_physnav_cues(dataset, out, split, frame_stride, max_steps, batch_size, lr, seed, threads, quiet) -> None:
    """PhysNav-DG's cue model (:mod:`mdnex.train.cues`): ``--max-steps`` (default 2500), ``--lr``
    (default 2e-3 when left at 1e-3), ``--batch-size`` (default 32 when left at 16)."""
    import mdnex
    from mdnex.train.cues import CueTrainOptions, train_cues

    if not str(out).endswith(".safetensors"):
        raise MdnexError(out, "the cue model is one file: give --out NAME.safetensors")
    if Path(dataset).resolve() in Path(out).resolve().parents:
        raise MdnexError(out, f"lies inside the dataset {dataset}; write the checkpoint elsewhere")
    try:
        opts = CueTrainOptions(split=split, frame_stride=frame_stride, steps=max_steps or 2500,
                               batch_size=batch_size if batch_size != 16 else 32,
                               lr=lr if lr != 1e-3 else 2e-3, seed=seed, threads=threads)
    except ValueError as e:
        raise MdnexError("mdnex train", str(e)) from None
    command = command_line()
    log = (lambda m: None) if quiet else (lambda m: click.echo(m, err=True))
    meta = train_cues(mdnex.open_dataset(dataset), Path(out), opts, command=command, log=log)
    click.echo(f"wrote {out}: {opts.steps} steps on {meta['label_counts']['samples']} samples, "
               f"final loss {meta['final_loss']:.4f}")
