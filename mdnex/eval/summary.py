"""``summary.json`` of an evaluation: the metric aggregates plus full provenance."""

from __future__ import annotations

import datetime as _dt
import os
import platform
import sys
from typing import Any, Sequence

from mdnex.eval.results import EpisodeResult
from mdnex.io.jsonsafe import json_safe


def hardware() -> dict:
    """Where the run happened: CPU model and count, memory, OS, Python, accelerator if torch is loaded."""
    info: dict[str, Any] = {"machine": platform.machine(), "system": platform.system(),
                            "release": platform.release(), "python": platform.python_version(),
                            "cpu_count": os.cpu_count()}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    info["cpu"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        info["cpu"] = platform.processor() or None
    try:
        info["memory_gb"] = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError, AttributeError):
        pass
    torch = sys.modules.get("torch")
    if torch is not None:
        info["torch"] = torch.__version__
        try:
            info["accelerator"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
        except Exception:  # a broken CUDA setup must not break the record
            info["accelerator"] = None
    return info


def _explanation_stats(results: Sequence[EpisodeResult]) -> dict:
    n = sum(len(r.steps) for r in results)
    with_text = sum(int(r.steps["explanation"].notna().sum()) for r in results if len(r.steps))
    return {"queries": int(n), "with_explanation": int(with_text)}


def _scores(results, ds, rules, mode) -> dict:
    from mdnex.eval.explain import explanation_scores

    try:
        return explanation_scores(results, ds, rules, mode)
    except ImportError:  # the scoring functions ship with the reference model
        return {}


def build_summary(results: Sequence[EpisodeResult], rules, ds, model_identity: dict, *, mode: str,
                  split: str | None, errors: dict[str, str], wall_s: float, workers: int, executor: str,
                  batch_size: int) -> dict:
    """Aggregate the per-episode results (closed loop: SR/SPL/CR through ``mdnex.metrics.summarize``)."""
    import mdnex
    from mdnex.eval.runner import latency_stats

    if mode == "closed-loop":
        try:
            from mdnex.metrics import summarize
        except ImportError:
            from mdnex.metrics.aggregate import summarize

        outcomes = [r.outcome for r in results]
        summary = dict(summarize(outcomes, rules, ds.fingerprint, model_identity)) if outcomes else {
            "episodes": 0, "rules_version": rules.version, "rules_hash": rules.hash,
            "dataset_fingerprint": ds.fingerprint, "model": model_identity}
    else:
        from mdnex.eval.openloop import open_loop_summary

        summary = open_loop_summary(results, rules, ds)
        summary.update({"rules_version": rules.version, "rules_hash": rules.hash,
                        "dataset_fingerprint": ds.fingerprint, "model": model_identity})
    failed = {r.episode_id: r.reason for r in results if r.status == "failed"}
    summary.update({
        "mode": mode, "split": split,
        "model_id": model_identity.get("name"), "config_hash": model_identity.get("config_hash"),
        "privileged": bool(model_identity.get("privileged")),
        "episodes_ok": sum(r.status == "ok" for r in results),  # results without a fault
        "plugin_faults": {"episodes": len(failed), "reasons": dict(sorted(failed.items()))},
        "not_evaluated": {"episodes": len(errors), "errors": dict(sorted(errors.items()))},
        "latency": latency_stats(results),
        "explanations": {**_explanation_stats(results), **_scores(results, ds, rules, mode)},
        "package_version": mdnex.__version__,
        "hardware": hardware(),
        "run": {"workers": int(workers), "executor": executor, "batch_size": int(batch_size),
                "wall_s": round(float(wall_s), 3),
                "finished_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")},
    })
    return json_safe(summary)
