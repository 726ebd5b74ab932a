"""``mdnex evaluate``: closed-loop or open-loop evaluation of a model plugin."""

from __future__ import annotations

import json
import sys

import click
import yaml

from mdnex.cli import main
from mdnex.cli.options import (
    agents_option,
    batch_size_option,
    executor_options,
    force_option,
    json_option,
    limit_option,
    mode_option,
    out_option,
    quiet_option,
    rules_option,
    split_option,
    workers_option,
)
from mdnex.errors import MdnexError
from mdnex.eval.config import EvalConfig, EvalMode


def parse_model_args(pairs: tuple[str, ...]) -> dict:
    """``KEY=VALUE`` pairs into constructor kwargs (values parsed as YAML scalars)."""
    out = {}
    for p in pairs:
        key, sep, value = p.partition("=")
        if not sep or not key.strip().isidentifier():
            raise MdnexError("--model-arg", f"expected KEY=VALUE, got {p!r}")
        try:
            out[key.strip()] = yaml.safe_load(value) if value != "" else ""
        except yaml.YAMLError:
            out[key.strip()] = value
    return out


@main.command("evaluate")
@click.argument("dataset", type=click.Path())
@click.option("--model", "model", required=True,
              help="Installed model name (mdnex models), module:Class or path/to/file.py:Class.")
@click.option("--checkpoint", type=click.Path(), default=None, help="Checkpoint passed to the model's from_checkpoint.")
@click.option("--model-arg", "model_args", multiple=True, metavar="KEY=VALUE",
              help="Model constructor argument (repeatable).")
@split_option()
@mode_option()
@workers_option()
@executor_options
@rules_option()
@batch_size_option(EvalConfig().batch_size, help="Episodes stepped together per work item.")
@limit_option(help="Evaluate only the first N episodes (sorted ids).")
@click.option("--latency-budget", "latency_budget", type=click.FloatRange(min=0.0), default=None,
              help="Per-query latency budget [s] instead of the rules' (0 = none); recorded in the results.")
@agents_option()
@click.option("--no-sandbox", "no_sandbox", is_flag=True,
              help="Run the plugin in-process instead of a child process (to debug it with pdb); "
                   "a hang or crash of the plugin then ends the run.")
@click.option("--query-timeout", "query_timeout", type=click.FloatRange(min=0.0, min_open=True), default=None,
              metavar="S", help="Hard limit [s] of every reset/act call of the sandboxed plugin; the child is "
                                "killed past it. Default: the latency budget x the call's episodes (at least "
                                "1 s; 120 s for resets and each child's first query). Not part of the run's "
                                "identity.")
@click.option("--allow-train-overlap", is_flag=True,
              help="Score a checkpoint on episodes it was trained on (same episode or log); refused by default.")
@out_option(help="Results folder (resumable).")
@json_option(help="Print summary.json instead of the headline.")
@force_option()
@quiet_option()
def evaluate_cmd(dataset, model, checkpoint, model_args, split, mode, workers, executor, address, rules,
                 batch_size, limit, latency_budget, agents, no_sandbox, query_timeout, allow_train_overlap, out,
                 as_json, force, quiet):
    """Evaluate MODEL on DATASET and write OUT/summary.json plus per-episode results.

    The plugin runs in a sandbox child process: a plugin that hangs, crashes or exits fails its
    episodes, not the run. Exit status 1 when an episode could not be evaluated (OUT/errors.json)
    or when no episode produced a result, i.e. every episode failed by a plugin fault or could not
    be evaluated (summary.json and errors.json are written first).
    """
    from mdnex.eval.runner import evaluate
    from mdnex.io.outputs import check_output_folder
    from mdnex.plugin import ModelSpec

    check_output_folder(out, "results", [dataset], force=force)

    config = EvalConfig(split=split, mode=mode, agents=agents, rules=rules, batch_size=batch_size, limit=limit,
                        workers=workers, executor=executor, address=address, latency_budget_s=latency_budget,
                        sandbox=not no_sandbox, query_timeout_s=query_timeout,
                        allow_train_overlap=allow_train_overlap, quiet=quiet)
    summary = evaluate(dataset, ModelSpec.of(model, checkpoint, parse_model_args(model_args)), out, config)
    if as_json:
        click.echo(json.dumps(summary, indent=2, sort_keys=True))
    else:
        click.echo(headline(summary))
    errors = summary.get("not_evaluated", {}).get("errors", {})
    if errors:
        first = next(iter(errors.values()))
        click.echo(f"error: {len(errors)} episode(s) could not be evaluated; first: {first}", err=True)
    if not summary.get("episodes_ok"):
        failed = summary.get("plugin_faults", {}).get("episodes", 0)
        where = f"{out}/summary.json" + (f" and {out}/errors.json" if errors else "")
        click.echo(f"mdnex evaluate: no episode produced a result ({failed} failed, {len(errors)} not "
                   f"evaluated; see {where})", err=True)
    if errors or not summary.get("episodes_ok"):
        sys.exit(1)


def headline(s: dict) -> str:
    """One line per run: the main numbers with their CIs."""
    name = s.get("model_id") or s.get("model", {}).get("name")
    if s.get("mode") == EvalMode.OPEN_LOOP:
        ol = s.get("open_loop", {})
        parts = [f"{k}={ol[k]:.4g}" for k in ("steer_mae_rad", "speed_mae_mps", "l2_stp3_3s_m", "l2_uniad_3s_m")
                 if isinstance(ol.get(k), (int, float))]
        return f"{name} open-loop on {s.get('episodes_scored', s.get('episodes'))} episodes: " + ", ".join(parts)

    def ci(k: str) -> str:
        v, c = s.get(k), s.get(f"{k}_ci95")
        if not isinstance(v, (int, float)):
            return f"{k}=n/a"
        return f"{k}={v:.3f}" + (f" [{c[0]:.3f}, {c[1]:.3f}]" if isinstance(c, (list, tuple)) and len(c) == 2
                                 and all(isinstance(x, (int, float)) for x in c) else "")
    faults = s.get("plugin_faults", {}).get("episodes", 0)
    return (f"{name} closed-loop on {s.get('episodes')} episodes: {ci('sr')}, {ci('spl')}, {ci('collision_rate')}"
            + (f", {faults} plugin fault(s)" if faults else ""))
