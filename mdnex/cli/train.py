"""``mdnex train``: train the bundled XYZ-Drive model on an MD-NEX dataset."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

import click

from mdnex.cli import main
from mdnex.errors import MdnexError


@main.command("train")
@click.argument("dataset", type=click.Path(file_okay=False))
@click.option("--model", "model_name", default="xyz-drive", show_default=True, help="Model to train (xyz-drive).")
@click.option("--config", "config_name", default="tiny", show_default=True, help="XYZ-Drive config: tiny | paper.")
@click.option("--ablation", default=None, help="Table 1 ablation id (A1 ... G2).")
@click.option("--epochs", type=float, default=1.0, show_default=True, help="Passes over the training samples.")
@click.option("--max-steps", type=int, default=None, help="Stop after this many optimiser steps (wins over --epochs).")
@click.option("--batch-size", type=int, default=16, show_default=True)
@click.option("--lr", type=float, default=1e-3, show_default=True)
@click.option("--split", default="train", show_default=True, help="Episodes of this split; 'all' for every episode.")
@click.option("--frame-stride", type=int, default=1, show_default=True, help="Use every n-th query frame.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--route-inputs", type=click.Choice(["logged", "navigation"]), default="logged", show_default=True,
              help="Route inputs to train on: the stored logged-path ones (consistent with the expert labels) "
                   "or the rules' navigation route (what the closed loop gives).")
@click.option("--threads", type=int, default=1, show_default=True,
              help="torch CPU threads (the tiny model gains nothing from more; busy CPUs make them slower).")
@click.option("--save-every", type=int, default=100, show_default=True, help="Resume-state interval [steps].")
@click.option("--no-resume", is_flag=True, help="Start over even if a resume state exists.")
@click.option("--out", required=True, type=click.Path(), help="Checkpoint file (*.safetensors) or folder.")
@click.option("-q", "--quiet", is_flag=True, help="No progress lines.")
def train_cmd(dataset, model_name, config_name, ablation, epochs, max_steps, batch_size, lr, split, frame_stride,
              seed, route_inputs, threads, save_every, no_resume, out, quiet) -> None:
    """Train XYZ-Drive on DATASET and write the checkpoint OUT (+ .json, .loss.png, .train.safetensors)."""
    if model_name != "xyz-drive":
        raise MdnexError(model_name, "only xyz-drive can be trained by mdnex train")
    from mdnex.models.xyz_drive.config import apply_ablation, get_config
    from mdnex.train import TrainOptions, train

    from mdnex.io.outputs import check_output_folder

    if not str(out).endswith(".safetensors"):  # a checkpoint folder: never someone else's, never the dataset
        check_output_folder(out, "checkpoint", [dataset])
    elif Path(dataset).resolve() in Path(out).resolve().parents:
        raise MdnexError(out, f"lies inside the dataset {dataset}; write the checkpoint elsewhere")
    config = apply_ablation(get_config(config_name), ablation).replace(seed=seed)
    try:
        options = TrainOptions(epochs=epochs, max_steps=max_steps, batch_size=batch_size, lr=lr,
                               split=None if split == "all" else split, frame_stride=frame_stride,
                               save_every=save_every, threads=threads, route_inputs=route_inputs)
    except ValueError as e:
        raise MdnexError("mdnex train", str(e)) from None
    command = "mdnex " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    log = (lambda m: None) if quiet else (lambda m: click.echo(m, err=True))
    side = train(dataset, config, out, options, resume=not no_resume, command=command, log=log)
    fin = side.get("final") or {}
    click.echo(f"wrote {out}: {side['steps']} steps, final loss {fin.get('total', float('nan')):.4f} "
               f"(act {fin.get('act', float('nan')):.4f})")
