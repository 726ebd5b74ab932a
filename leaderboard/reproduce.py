"""``mdnex reproduce``: the main job, end to end, resumable stage by stage.

Stages (each a child process; markers under ``OUT/.stages``; timings in ``OUT/stages.json``)::

    synth                     synthesize(OUT/raw, SynthConfig)                (only without --data)
    synth-bddx                synthesize(OUT/raw-bddx, BDD-X clips only)      (only without --data)
    convert-*                 convert_nuscenes / convert_waymo / convert_bddx with the rules' episode window
    subset                    build_preset(md-nex-outdoor-nw)                 (test floor: min_test_episodes)
    subset-full               build_preset(md-nex-outdoor): BDD-X + nuScenes + Waymo (with BDD-X inputs)
    evaluate-<model>          evaluate(DS, M(**CLOSED_LOOP_ARGS[M]), OUT/eval/v<major>-<rules hash8>/log/<model>,
                                       EvalConfig(split=test, mode=closed-loop, agents=log))
    evaluate-<model>-reactive the same with agents=reactive, into OUT/eval/v<major>-<rules hash8>/reactive/<model>
    explain-bddx-<model>      evaluate(BDD-X dataset, M, ..., EvalConfig(split=test, mode=open-loop)):
                              explanation scores against the BDD-X test split's human text
    report                    leaderboard tables (OUT/leaderboard.*), per-scenario tables (OUT/scenarios.*),
                              comparison table, explanation table (OUT/explanations.md), HTML report (OUT/report/)

Every bundled model (:data:`mdnex.plugin.BUILTIN_MODELS`) is evaluated in every agent mode
(:data:`AGENTS`: logged and reactive agents) unless the configuration names fewer.

Each stage is a call of a library function (the ``run_*`` functions below) with its
configuration's fields as JSON keyword arguments; each does what the matching ``mdnex``
command does (output folder checks, and a failure for what makes the command exit non-zero).
"""

from __future__ import annotations

import dataclasses
import glob
import json
import sys
from dataclasses import dataclass
from pathlib import Path

from mdnex.constants import Split
from mdnex.converters.bddx.convert import Inputs as BddxInputs
from mdnex.converters.bddx.convert import convert_bddx
from mdnex.converters.nuscenes import convert_nuscenes
from mdnex.converters.waymo.convert import convert_waymo
from mdnex.errors import MdnexError
from mdnex.eval.config import EvalConfig, EvalMode
from mdnex.eval.runner import evaluate
from mdnex.io.atomic import write_bytes_atomic
from mdnex.io.outputs import check_output_folder
from mdnex.leaderboard.report import write_report
from mdnex.leaderboard.results import load_results
from mdnex.leaderboard.scenarios import load_scenarios, scenario_summary_tables, scenario_tables
from mdnex.leaderboard.stages import STAGES_JSON, Stage, StageRecord, run_pipeline
from mdnex.leaderboard.tables import explanation_table, full_tables, render, sota_tables
from mdnex.metrics.rules import DEFAULT_RULES, load_rules
from mdnex.plugin import BUILTIN_MODELS, ModelSpec
from mdnex.sim.reactive import AGENT_MODES, AgentMode
from mdnex.subset.presets import build_preset
from mdnex.synth.bddx_writer import CSV_NAME as BDDX_CSV
from mdnex.synth.run import SynthConfig, synthesize

DEFAULT_MODELS = tuple(BUILTIN_MODELS)
"""Every bundled model, in :data:`mdnex.plugin.BUILTIN_MODELS` order (the one list of them)."""
AGENTS = AGENT_MODES
"""Agent modes evaluated by default: agents replay their logs, then react (``mdnex evaluate --agents``)."""
PRESET = "md-nex-outdoor-nw"
FULL_PRESET = "md-nex-outdoor"
"""The full benchmark (BDD-X + nuScenes + Waymo), built beside :data:`PRESET` when BDD-X clips are among the inputs."""
EXPLAIN = ("xyz-drive",)
"""The bundled models that write explanations: scored open loop on the BDD-X test split's human text."""
CLOSED_LOOP_ARGS = {"xyz-drive": {"explain_every": 10}}
"""Model arguments of the closed-loop evaluations: XYZ-Drive writes a new explanation every 10th query
(once a second at 10 Hz) and repeats it in between; its actions are the same (docs/model.md)."""
COMPARE = ("physnav-dg", "xyz-drive")
"""The measured models of the headline comparison (paper Table 2)."""
PHYSNAV_NOTE = ("measured physnav-dg is PhysNav-DG re-implemented from the paper's description "
                "(mdnex.models.baselines.physnav_dg): noisy sensors and no given localisation, a learned camera-cue "
                "branch standing in for its VLM")
DEFAULT_MIN_TEST_EPISODES = 50
RAW, RAW_BDDX, DATASETS, EVAL, REPORT = "raw", "raw-bddx", "datasets", "eval", "report"
SCENARIOS_MD, SCENARIOS_CSV = "scenarios.md", "scenarios.csv"
"""Per-scenario SR % / CR per model (printed at the end) and the per-scenario records with CIs."""
EXPLANATIONS_MD = "explanations.md"
"""BLEU-4 / ROUGE-L / CIDEr-lite / consistency of each explaining model on the BDD-X test split (printed at the end)."""
PROVENANCE = "mdnex reproduce"
"""The command recorded by the datasets the stages write (stable, so it never changes a stage's key)."""


@dataclass(frozen=True)
class ReproduceConfig:
    """What to run. ``data`` empty = the embedded default world (``mdnex synth``)."""

    out: Path
    data: tuple[Path, ...] = ()
    models: tuple[str, ...] = DEFAULT_MODELS
    agents: tuple[str, ...] = AGENTS
    """Agent modes; each model is evaluated once per mode, into its own folder (:func:`eval_dir`)."""
    quiet: bool = False
    scenes: int | None = None
    bddx_clips: int | None = None
    """BDD-X clips of the default world (``None``: as many as ``scenes``; 0: no BDD-X, no full preset)."""
    seed: int = 0
    min_test_episodes: int = DEFAULT_MIN_TEST_EPISODES
    workers: int = 1
    jobs: int = 2
    """Independent stages run at once (the two converters; evaluations of different models)."""
    rules: str = DEFAULT_RULES
    split: str = Split.TEST.value
    checkpoints: tuple[tuple[str, str], ...] = ()
    """(model, checkpoint path) pairs: each such model is evaluated from that checkpoint."""

    def __post_init__(self) -> None:
        if not self.models:
            raise ValueError("ReproduceConfig: at least one model")
        if len(set(self.models)) != len(self.models):
            raise ValueError("ReproduceConfig: a model is listed twice")
        if not self.agents or len(set(self.agents)) != len(self.agents):
            raise ValueError("ReproduceConfig: at least one agent mode, none twice")
        bad = [a for a in self.agents if a not in AGENT_MODES]
        if bad:
            raise ValueError(f"ReproduceConfig: unknown agent mode {bad[0]!r}; choose from {', '.join(AGENT_MODES)}")
        if self.min_test_episodes < 0 or self.workers < 1 or self.jobs < 1:
            raise ValueError("ReproduceConfig: min_test_episodes >= 0, workers >= 1 and jobs >= 1")
        if self.scenes is not None and self.scenes < 1:
            raise ValueError("ReproduceConfig: scenes must be >= 1")
        if self.bddx_clips is not None and self.bddx_clips < 0:
            raise ValueError("ReproduceConfig: bddx_clips must be >= 0")
        unknown = {m for m, _ in self.checkpoints} - set(self.models)
        if unknown:
            raise ValueError(f"ReproduceConfig: checkpoint given for a model not evaluated: {sorted(unknown)}")


# --- stage functions (run in the stage's child process) -------------------------------------------

def config_fields(config) -> dict:
    """A configuration dataclass as JSON keyword arguments for a stage (see :func:`config_from`)."""
    return dataclasses.asdict(config)


def config_from(cls: type, fields: dict):
    """The configuration ``cls`` from :func:`config_fields` output (JSON lists back to tuples)."""
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def run_synth(out: str, config: dict, workers: int, quiet: bool) -> None:
    """:func:`mdnex.synth.run.synthesize` into ``out`` (``mdnex synth``)."""
    check_output_folder(out, "synth")
    synthesize(out, config_from(SynthConfig, config), workers=workers,
               progress=None if quiet else lambda product, name: _stderr(f"synth {product} {name}"))


def _failed(what: str, failed: dict) -> None:
    """A converter's failed items as the stage's error (a partial result when it wrote episodes)."""
    if failed:
        item, msg = sorted(failed.items())[0]
        raise MdnexError(what, f"{len(failed)} item(s) failed; first: {item}: {msg}")


def run_convert_nuscenes(dataroot: str, version: str, out: str, window_s: float | None, stride_s: float | None,
                         workers: int, quiet: bool) -> None:
    """:func:`mdnex.converters.nuscenes.convert_nuscenes` (``mdnex convert nuscenes``)."""
    check_output_folder(out, "dataset", [dataroot])
    s = convert_nuscenes(dataroot, version, out, workers=workers, window_s=window_s, stride_s=stride_s,
                         command=PROVENANCE, quiet=quiet)
    _failed(f"nuscenes {version}", s.failed)


def run_convert_waymo(inputs: list[str], out: str, window_s: float | None, stride_s: float | None, workers: int,
                      quiet: bool) -> None:
    """:func:`mdnex.converters.waymo.convert.convert_waymo` (``mdnex convert waymo``)."""
    check_output_folder(out, "dataset", [p for p in inputs if Path(p).exists()])
    s = convert_waymo(inputs, out, workers=workers, window_s=window_s, stride_s=stride_s, quiet=quiet,
                      command=PROVENANCE)
    _failed("waymo", s.failed)


def run_convert_bddx(annotations: str, videos: str | None, info: str | None, splits: str | None, out: str,
                     window_s: float | None, stride_s: float | None, workers: int, quiet: bool) -> None:
    """:func:`mdnex.converters.bddx.convert.convert_bddx` (``mdnex convert bddx``)."""
    inputs = [Path(p) for p in (annotations, videos, info, splits) if p]
    check_output_folder(out, "dataset", [p if p.is_dir() else p.parent for p in inputs if p.exists()])
    s = convert_bddx(BddxInputs(annotations, videos, info, splits), out, workers=workers, window_s=window_s,
                     stride_s=stride_s, command=PROVENANCE, quiet=quiet,
                     warn=None if quiet else lambda line: _stderr(f"warning: {line}"))
    _failed("bddx", s.failed)


def run_subset(inputs: list[str], out: str, preset: str, min_test_episodes: int) -> None:
    """:func:`mdnex.subset.presets.build_preset`, replacing ``out`` (the stage marker, not the folder,
    decides whether to rebuild)."""
    build_preset(inputs, out, name=preset, min_test_episodes=min_test_episodes, overwrite=True, command=PROVENANCE)


def run_evaluate(dataset: str, model: str, checkpoint: str | None, out: str, config: dict,
                 model_args: dict | None = None) -> None:
    """:func:`mdnex.eval.runner.evaluate` (``mdnex evaluate``, ``model_args`` as its ``--model-arg``): fails,
    as the command exits 1, when an episode could not be evaluated or none produced a result (the summary
    is written first)."""
    check_output_folder(out, "results", [dataset])
    summary = evaluate(dataset, ModelSpec.of(model, checkpoint, model_args), out, config_from(EvalConfig, config))
    errors = summary.get("not_evaluated", {}).get("errors", {})
    if errors:
        raise MdnexError(out, f"{len(errors)} episode(s) could not be evaluated; first: {next(iter(errors.values()))}")
    if not summary.get("episodes_ok"):
        raise MdnexError(out, "no episode produced a result (see summary.json)")


# --- source discovery (--data) ------------------------------------------------------------------

def discover(paths: tuple[Path, ...]) -> dict[str, list]:
    """Find nuScenes dataroots (with their versions), Waymo inputs (TFRecords, v2 Parquet roots) and BDD-X
    clips (an annotation CSV with a ``videos/`` folder beside it: :func:`bddx_inputs`).

    Returns ``{"nuscenes": [(dataroot, version), ...], "waymo": [path, ...], "bddx": [BddxInputs, ...]}``.
    """
    found: dict[str, list] = {"nuscenes": [], "waymo": [], "bddx": []}
    for p in paths:
        p = Path(p)
        if not p.exists():
            raise MdnexError(p, "no such data folder")
        roots = [p] + ([c for c in sorted(p.iterdir()) if c.is_dir()] if p.is_dir() else [])
        for r in roots:
            if not r.is_dir():
                continue
            for v in sorted(r.glob("v1.0-*")):
                if (v / "scene.json").is_file() and (v / "sample.json").is_file():
                    found["nuscenes"].append((r, v.name))
        tf = sorted({Path(f) for f in glob.glob(str(p / "**" / "*.tfrecord*"), recursive=True)}) if p.is_dir() \
            else ([p] if ".tfrecord" in p.name else [])
        # Perception v2: a root holding component folders of Parquet files (vehicle_pose/ ...)
        v2 = sorted({Path(f).parent.parent for f in glob.glob(str(p / "**" / "vehicle_pose" / "*.parquet"),
                                                              recursive=True)}) if p.is_dir() else []
        found["waymo"] += [f for f in tf + v2 if f not in found["waymo"]]
        csvs = sorted({Path(f) for f in glob.glob(str(p / "**" / BDDX_CSV), recursive=True)}) if p.is_dir() \
            else ([p] if p.name == BDDX_CSV else [])
        found["bddx"] += [b for b in map(bddx_inputs, csvs) if b is not None and b not in found["bddx"]]
    if not found["nuscenes"] and not found["waymo"]:
        raise MdnexError(", ".join(map(str, paths)), "no nuScenes dataroot (v1.0-*/scene.json, sample.json) "
                         "or Waymo TFRecord found")
    return found


def bddx_inputs(csv: Path) -> BddxInputs | None:
    """The BDD-X inputs laid out around an annotation CSV: ``videos/``, ``info/`` and the split files
    beside it (the layout of ``mdnex synth --formats bddx``). None without ``videos/``: the published CSV
    alone makes only annotation-only records, nothing the main job scores."""
    root = csv.parent
    if not (root / "videos").is_dir():
        return None
    return BddxInputs(str(csv), str(root / "videos"), str(root / "info") if (root / "info").is_dir() else None,
                      str(root) if (root / "train.txt").is_file() else None)


# --- plan ----------------------------------------------------------------------------------------

def _window(rules_name: str) -> tuple[float | None, float | None]:
    ep = load_rules(rules_name).episode
    return ep.window_s, ep.stride_s


def plan(cfg: ReproduceConfig) -> list[Stage]:
    """The stage list for ``cfg``."""
    out = Path(cfg.out).resolve()  # stage keys and stage arguments must not depend on the cwd
    me = __name__
    stages: list[Stage] = []
    window_s, stride_s = _window(cfg.rules)
    conv_deps: tuple[str, ...] = ()
    if not cfg.data:
        raw = out / RAW
        synth = SynthConfig(seed=cfg.seed) if cfg.scenes is None else SynthConfig(scenes=cfg.scenes, seed=cfg.seed)
        # synth is the one stage nothing runs beside: give it every job slot (output is
        # byte-identical for any worker count)
        stages.append(Stage("synth", f"{me}:run_synth",
                            {"out": str(raw), "config": config_fields(synth), "workers": max(cfg.workers, cfg.jobs),
                             "quiet": cfg.quiet}, outputs=(f"{RAW}/nuscenes",)))
        sources = {"nuscenes": [(raw / "nuscenes", "v1.0-synth")], "waymo": [raw / "waymo"], "bddx": []}
        conv_deps = ("synth",)
        clips = synth.scenes if cfg.bddx_clips is None else cfg.bddx_clips
        if clips:
            # its own folder and stage: runs beside the converters, and the default world's other
            # files stay byte-identical whether or not BDD-X clips are made
            bddx = SynthConfig(scenes=clips, seed=cfg.seed, formats=("bddx",))
            stages.append(Stage("synth-bddx", f"{me}:run_synth",
                                {"out": str(out / RAW_BDDX), "config": config_fields(bddx), "workers": cfg.workers,
                                 "quiet": cfg.quiet}, outputs=(f"{RAW_BDDX}/bddx",), after=conv_deps))
            root = out / RAW_BDDX / "bddx"
            sources["bddx"] = [BddxInputs(str(root / BDDX_CSV), str(root / "videos"), str(root / "info"), str(root))]
    else:
        sources = discover(cfg.data)
    converted: list[str] = []
    window = {"window_s": window_s, "stride_s": stride_s, "workers": cfg.workers, "quiet": cfg.quiet}
    for i, (root, version) in enumerate(sources["nuscenes"]):
        name = f"convert-nuscenes{'' if i == 0 else f'-{i}'}"
        ds = f"{DATASETS}/{name.removeprefix('convert-')}"
        stages.append(Stage(name, f"{me}:run_convert_nuscenes",
                            {"dataroot": str(root), "version": version, "out": str(out / ds), **window},
                            outputs=(ds,), after=conv_deps, partial_ok=(f"{ds}/mdnex.json",)))
        converted.append(ds)
    if sources["waymo"]:
        ds = f"{DATASETS}/waymo"
        stages.append(Stage("convert-waymo", f"{me}:run_convert_waymo",
                            {"inputs": [str(p) for p in sources["waymo"]], "out": str(out / ds), **window},
                            outputs=(ds,), after=conv_deps, partial_ok=(f"{ds}/mdnex.json",)))
        converted.append(ds)
    bddx_sets = []
    for i, b in enumerate(sources["bddx"]):
        name = f"convert-bddx{'' if i == 0 else f'-{i}'}"
        ds = f"{DATASETS}/{name.removeprefix('convert-')}"
        stages.append(Stage(name, f"{me}:run_convert_bddx", {**dataclasses.asdict(b), "out": str(out / ds), **window},
                            outputs=(ds,), after=("synth-bddx",) if not cfg.data else (),
                            partial_ok=(f"{ds}/mdnex.json",)))
        converted.append(ds)
        bddx_sets.append((name, ds))
    conv_names = tuple(s.name for s in stages if s.name.startswith("convert-"))
    driving = [ds for ds in converted if ds not in dict(bddx_sets).values()]
    bench = f"{DATASETS}/{PRESET}"
    # the paper's subset leaves BDD-X out, so it does not wait for it (its episodes are the same either way)
    stages.append(Stage("subset", f"{me}:run_subset",
                        {"inputs": [str(out / ds) for ds in driving], "out": str(out / bench), "preset": PRESET,
                         "min_test_episodes": cfg.min_test_episodes}, outputs=(bench,),
                        after=tuple(n for n in conv_names if not n.startswith("convert-bddx"))))
    if bddx_sets:
        full = f"{DATASETS}/{FULL_PRESET}"
        stages.append(Stage("subset-full", f"{me}:run_subset",
                            {"inputs": [str(out / ds) for ds in converted], "out": str(out / full),
                             "preset": FULL_PRESET, "min_test_episodes": cfg.min_test_episodes},
                            outputs=(full,), after=conv_names))
    evals = []
    ckpts = dict(cfg.checkpoints)
    for agents in cfg.agents:
        config = config_fields(EvalConfig(split=cfg.split, mode=EvalMode.CLOSED_LOOP, agents=agents, rules=cfg.rules,
                                          workers=cfg.workers, quiet=cfg.quiet))
        for m in cfg.models:
            res = f"{eval_dir(cfg.rules, agents)}/{m}"
            name = evaluate_stage(m, agents)
            stages.append(Stage(name, f"{me}:run_evaluate",
                                {"dataset": str(out / bench), "model": m,
                                 "checkpoint": str(Path(ckpts[m]).resolve()) if m in ckpts else None,
                                 "out": str(out / res), "config": config, "model_args": CLOSED_LOOP_ARGS.get(m, {})},
                                outputs=(f"{res}/summary.json",), after=("subset",)))
            evals.append(name)
    explain = [m for m in cfg.models if m in EXPLAIN] if bddx_sets else []
    if explain:
        config = config_fields(EvalConfig(split=Split.TEST.value, mode=EvalMode.OPEN_LOOP, rules=cfg.rules,
                                          workers=cfg.workers, quiet=cfg.quiet))
        for conv, ds in bddx_sets:
            for m in explain:
                res = f"{explain_dir(cfg.rules, ds)}/{m}"
                name = f"explain-{ds.removeprefix(f'{DATASETS}/')}-{m}"
                stages.append(Stage(name, f"{me}:run_evaluate",
                                    {"dataset": str(out / ds), "model": m,
                                     "checkpoint": str(Path(ckpts[m]).resolve()) if m in ckpts else None,
                                     "out": str(out / res), "config": config},
                                    outputs=(f"{res}/summary.json",), after=(conv,)))
                evals.append(name)
    stages.append(Stage("report", f"{me}:finish",
                        {"out": str(out), "data": str(out / bench), "models": list(cfg.models),
                         "evals": eval_dir(cfg.rules), "agents": list(cfg.agents),
                         "explained": [f"{explain_dir(cfg.rules, ds)}/{m}" for _, ds in bddx_sets for m in explain]},
                        outputs=(f"{REPORT}/index.html", "leaderboard.md", SCENARIOS_MD), after=tuple(evals)))
    return stages


def explain_dir(rules: str, dataset: str) -> str:
    """``eval/v<major>-<hash8>/open-loop/<dataset name>``: the open-loop explanation runs on one BDD-X dataset."""
    return f"{eval_dir(rules)}/{EvalMode.OPEN_LOOP.value}/{Path(dataset).name}"


def evaluate_stage(model: str, agents: str = AgentMode.LOG) -> str:
    """Stage name of one evaluation: ``evaluate-<model>`` (logged agents), ``evaluate-<model>-<agents>``."""
    return f"evaluate-{model}" if agents == AgentMode.LOG else f"evaluate-{model}-{agents}"


# --- final stage -----------------------------------------------------------------------------------

def comparison_tables(results):
    """PhysNav-DG vs XYZ-Drive (measured) beside their reported rows (paper Table 2)."""
    pick = [r for r in results if r.model in COMPARE] or results
    tables = sota_tables(pick, title="PhysNav-DG vs XYZ-Drive")
    keep = {"PhysNav-DG", "XYZ-Drive"}
    out = []
    for t in tables:
        idx = [i for i, rec in enumerate(t.records) if rec["kind"] == "measured" or rec["model"] in keep]
        notes = tuple(t.notes) + (PHYSNAV_NOTE,)
        out.append(type(t)(t.title, t.columns, tuple(t.cells[i] for i in idx), tuple(t.records[i] for i in idx),
                           notes, t.kind, t.meta))
    return out


def eval_dir(rules: str, agents: str | None = None) -> str:
    """``eval/v<major>-<hash8>``: results of each rules file in their own folder, never mixed (and a
    changed rules file reruns the evaluations instead of reusing them); with ``agents``,
    ``eval/v<major>-<hash8>/<agents>``: each agent mode in its own folder below it."""
    r = load_rules(rules)
    base = f"{EVAL}/v{r.version.split('.')[0]}-{r.hash[:8]}"
    return base if agents is None else f"{base}/{agents}"


def result_dirs(evals: Path, models: list[str], agents: list[str] | None) -> dict[str, list[Path]]:
    """{agent mode: evaluation folders holding a summary} under ``evals`` (``eval/v<major>-<hash8>``).

    ``agents`` None: the layout before agent modes (``evals/<model>``, logged agents). Otherwise
    ``evals/<agents>/<model>``; for logged agents a model found only at ``evals/<model>`` (an output
    folder of that layout) is read from there."""
    if agents is None:
        return {AgentMode.LOG: [evals / m for m in models if (evals / m / "summary.json").exists()]}
    out: dict[str, list[Path]] = {}
    for a in agents:
        found = []
        for m in models:
            for d in (evals / a / m, *((evals / m,) if a == AgentMode.LOG else ())):
                if (d / "summary.json").exists():
                    found.append(d)
                    break
        out[a] = found
    return out


def finish(out: str, data: str | None, models: list[str], evals: str = EVAL, agents: list[str] | None = None,
           explained: list[str] | None = None) -> None:
    """Leaderboard files, per-scenario tables, the comparison table and the HTML report from the
    evaluations under ``OUT/<evals>`` (:func:`result_dirs`); the explanation table from the open-loop
    runs ``explained`` (folders under ``OUT``)."""
    o = Path(out)
    runs = [o / d for d in explained or () if (o / d / "summary.json").exists()]
    explain = explanation_table(load_results(runs)) if runs else []
    write_bytes_atomic(o / EXPLANATIONS_MD, (render(explain, "md") if explain else
                                             "no explanation scores (no BDD-X clips with videos)\n").encode())
    by_mode = result_dirs(o / evals, models, agents)
    if not any(by_mode.values()):
        raise MdnexError(o / evals, "no evaluation results")
    results = load_results([d for dirs in by_mode.values() for d in dirs])
    sota, full = sota_tables(results), full_tables(results)
    closed = [r for r in results if not r.open_loop_only]
    scen, summary = [], []
    if data and Path(data).is_dir():
        fp, labels = load_scenarios(data)
        closed = [r for r in closed if r.dataset_fingerprint == fp]
        if closed:
            scen, summary = scenario_tables(closed, {fp: labels}), scenario_summary_tables(closed, {fp: labels})
    write_bytes_atomic(o / "leaderboard.md", "\n".join(render(t, "md") for t in (sota, full, scen) if t).encode())
    write_bytes_atomic(o / "leaderboard.json", render(sota + full, "json").encode())
    write_bytes_atomic(o / "leaderboard.csv", render(full, "csv").encode())
    write_bytes_atomic(o / "leaderboard.tex", render(sota, "latex").encode())
    write_bytes_atomic(o / SCENARIOS_MD, (render(summary, "md") if summary else
                                          "no per-scenario results (no dataset episodes table)\n").encode())
    write_bytes_atomic(o / SCENARIOS_CSV, render(scen, "csv").encode())
    write_bytes_atomic(o / "comparison.md", render(comparison_tables(results), "md").encode())
    stages = []
    if (o / STAGES_JSON).exists():
        stages = json.loads((o / STAGES_JSON).read_text()).get("stages", [])
    modes = ", ".join(a for a, d in by_mode.items() if d)
    write_report(results, o / REPORT, data=data if data and Path(data).is_dir() else None,
                 title="MD-NEX Outdoor-Driving: mdnex reproduce",
                 intro="Measured rows: closed-loop evaluation by mdnex on the test split of the "
                       f"{PRESET} subset, agent modes: {modes} (one table each). "
                       "Reported rows: published numbers, shown for reference only.",
                 stages=stages, extra=explain)


def reproduce(cfg: ReproduceConfig, echo=print) -> list[StageRecord]:
    """Run (or resume) the whole job; prints the comparison table and the per-scenario SR / CR at the end."""
    stages = plan(cfg)
    records = run_pipeline(stages, cfg.out, quiet=cfg.quiet, echo=echo, jobs=cfg.jobs)
    for name in ("comparison.md", EXPLANATIONS_MD, SCENARIOS_MD):
        p = Path(cfg.out) / name
        if p.exists():
            echo(p.read_text())
    total = sum(r.wall_s for r in records if r.status == "done")
    peak = max((r.peak_rss_mb for r in records), default=0.0)
    echo(f"report: {Path(cfg.out) / REPORT / 'index.html'}; stages: {Path(cfg.out) / STAGES_JSON} "
         f"(this run {total:.1f} s, peak {peak:.0f} MB)")
    return records
