"""Leaderboard tables (SOTA, full, ablations) and their renderers (md, latex, csv, html, json).

Only results scored under the same rules (version + hash) on the same dataset
(fingerprint), agent mode and track share a table; each other combination gets its own
table, titled with it. The tracks (``sensor``: camera / BEV / goal / ego / CAN only;
``perception-given``: also the tracked agents or signal states; ``mdnex.sim.contract``) are
ranked in separate tables. Reported rows (from the registry) are separate rows with kind ``reported``. Privileged
(oracle) results get their own section at the end of a table: their metrics, no rank, and
no part in the ranked models' tie-band bootstrap; they appear in the table of every track
that shares their rules, dataset and agent mode.
"""

from __future__ import annotations

import csv
import html
import io
import json
from dataclasses import dataclass, field

import numpy as np

from mdnex.errors import MdnexError
from mdnex.io.jsonsafe import finite_or_none as _num
from mdnex.leaderboard.ranking import metrics_paired, paired_mean_diff, rank_models
from mdnex.leaderboard.reported import ReportedResult, load_reported
from mdnex.leaderboard.results import ModelResult, group_compatible
from mdnex.sim.contract import Track
from mdnex.sim.reactive import AgentMode

TABLE_KINDS = ("sota", "full", "ablations")
FORMATS = ("md", "latex", "csv", "html", "json")
DASH = "—"

# extra metric families found in summary.json (flattened keys), in display order
_FAMILIES = (
    ("open-loop", ("open_loop.", "openloop.", "open_loop_")),
    ("explanation", ("explanation.", "explanations.", "explain.", "explanation_")),
    ("latency", ("latency.", "latency_")),
    ("params", ("param", "n_params", "parameters")),
)
_SKIP_SUFFIX = ("_ci95", "_std", ".queries", ".steps", ".with_explanation", ".n_with_reference",
                ".episodes", "_share")
"""Counts and dispersion fields stay in summary.json; the table shows the metrics themselves."""
_SUBRATES = {"cr_contact": "Contact rate", "cr_at_fault": "At-fault collision rate"}
PRIVILEGED_HEADING = "Privileged (oracle) — not ranked"
"""Heading of the section that holds the privileged rows in every table format."""
PRIVILEGED_NOTE = ("privileged (oracle) rows read the logged expert actions: shown with their metrics for "
                   "reference, never ranked and left out of the tie-band bootstrap")


@dataclass(frozen=True)
class Table:
    """A rendered-ready table: formatted ``cells`` for text formats, ``records`` for csv/json.

    Rows whose record has ``"privileged": True`` come last and form their own section
    (see :meth:`sections`).
    """

    title: str
    columns: tuple[str, ...]
    cells: tuple[tuple[str, ...], ...]
    records: tuple[dict, ...]
    notes: tuple[str, ...] = ()
    kind: str = "sota"
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if any(len(r) != len(self.columns) for r in self.cells):
            raise ValueError(f"Table {self.title!r}: a row has the wrong number of cells")
        if len(self.records) != len(self.cells):
            raise ValueError(f"Table {self.title!r}: records and cells differ in length")
        flags = [_is_privileged(rec) for rec in self.records]
        if flags != sorted(flags):
            raise ValueError(f"Table {self.title!r}: privileged rows must come after all other rows")

    def sections(self) -> list[tuple[str | None, list[int]]]:
        """(heading, row indices) in display order: the main rows (heading None), then the
        privileged rows under :data:`PRIVILEGED_HEADING`; empty sections are left out."""
        main = [i for i, rec in enumerate(self.records) if not _is_privileged(rec)]
        priv = [i for i, rec in enumerate(self.records) if _is_privileged(rec)]
        return [(h, rows) for h, rows in ((None, main), (PRIVILEGED_HEADING, priv)) if rows]


def _is_privileged(rec: dict) -> bool:
    return rec.get("privileged") is True


def fmt_value(v: float | None, pct: bool = False, digits: int = 3) -> str:
    if v is None:
        return DASH
    return f"{100 * v:.1f}" if pct else f"{v:.{digits}f}"


def fmt_ci(v: float | None, ci: tuple[float, float] | None, pct: bool = False, digits: int = 3) -> str:
    s = fmt_value(v, pct, digits)
    if v is None or ci is None:
        return s
    return f"{s} [{fmt_value(ci[0], pct, digits)}, {fmt_value(ci[1], pct, digits)}]"


def rules_cell(r: ModelResult) -> str:
    return f"{r.rules_version} ({r.rules_hash[:8]})"


def dataset_cell(r: ModelResult) -> str:
    return r.dataset_fingerprint[:12]


def extra_metrics(r: ModelResult) -> dict[str, dict[str, float]]:
    """{family: {metric: value}} of numeric summary fields beyond the headline."""
    out: dict[str, dict[str, float]] = {f: {} for f, _ in _FAMILIES}
    for key, v in r.flat.items():
        f = _num(v)
        if f is None or key.endswith(_SKIP_SUFFIX) or key.startswith("infractions."):
            continue
        low = key.lower()
        for fam, prefixes in _FAMILIES:
            if any(low.startswith(p) or (fam == "params" and p in low) or (fam == "latency" and p in low)
                   for p in prefixes):
                out[fam][key] = f
                break
    return out


def group_track(g: list[ModelResult]) -> str:
    """The track of a table's group: its ranked rows' (``privileged`` for a group of oracles only)."""
    return next((r.track for r in g if not r.privileged), Track.PRIVILEGED)


def _group_title(base: str, g: list[ModelResult], multi: bool, tracks: bool = False) -> str:
    """Title of a group's table; ``tracks``: the leaderboard holds more than one track (name each)."""
    r = g[0]
    agents = f", {r.agents} agents" if r.agents != AgentMode.LOG or multi else ""
    track = group_track(g)
    agents += f", {track} track" if track != Track.SENSOR or tracks else ""
    t = f"{base} — rules {r.rules_version} ({r.rules_hash[:8]}), dataset {r.dataset_fingerprint[:12]}{agents}"
    return t if multi else f"{base} — rules {r.rules_version}, dataset {r.dataset_fingerprint[:12]}{agents}"


def _several_tracks(groups) -> bool:
    return len({group_track(g) for g in groups if g}) > 1


def _group_meta(g: list[ModelResult]) -> dict:
    r = g[0]
    return {"rules_version": r.rules_version, "rules_hash": r.rules_hash,
            "dataset_fingerprint": r.dataset_fingerprint, "agents": r.agents, "track": group_track(g)}


def _check_mixed(groups, refuse_mixed: bool) -> None:
    """``refuse_mixed``: refuse results of different rules, datasets or agent modes (the tracks of one
    benchmark are separate tables, never a mix)."""
    bases = {g[0].base_key: g[0] for g in groups if g}
    if refuse_mixed and len(bases) > 1:
        keys = "; ".join(f"rules {r.rules_version}/{r.rules_hash[:8]} dataset {r.dataset_fingerprint[:12]} "
                         f"agents {r.agents}" for r in bases.values())
        raise MdnexError("leaderboard", f"results were scored under different rules, datasets or agent modes: {keys}")


def _sr_order(r: ModelResult) -> tuple[bool, float, str]:
    """Sort key: closed-loop rows first, then by SR (fraction, descending), then by label."""
    sr = r.metric("sr")
    return (sr is None, -(sr or 0.0), r.label)


def _ranked(g: list[ModelResult]) -> tuple[dict[int, tuple[int | None, str]], list[int], list[int],
                                           tuple[str, ...]]:
    """(ranks, main display order, privileged display order, notes) of one compatible group.

    ``ranks[i]`` = (rank or None, rank label) for each ranked row ``i`` of ``g``: the
    closed-loop, non-privileged results, ranked only against each other. The main order lists
    them by (rank, SR, label), then the unranked open-loop-only rows. Privileged rows (by SR)
    are listed apart: no rank, and they take no part in the bootstrap or its common episodes.
    """
    closed = [i for i, r in enumerate(g) if not r.open_loop_only and not r.privileged]
    opened = [i for i, r in enumerate(g) if r.open_loop_only and not r.privileged]
    priv = sorted((i for i, r in enumerate(g) if r.privileged), key=lambda i: _sr_order(g[i]))
    sub = [g[i] for i in closed]
    if sub and all(len(r.outcomes) for r in sub):
        rk = rank_models([r.label for r in sub], [r.outcomes for r in sub],
                         pair=lambda i, j: metrics_paired(sub[i], sub[j]))
        order = sorted(range(len(sub)), key=lambda i: (rk.rank[i], -(sub[i].metric("sr") or 0.0), sub[i].label))
        note = (f"ranks: paired log-clustered bootstrap on SR over {rk.n_common} common episodes; "
                "'=' marks a statistical tie band")
    else:
        rk = None
        order = sorted(range(len(sub)), key=lambda i: _sr_order(sub[i]))
        note = ("ranks unavailable: per-episode outcomes missing; sorted by SR" if sub
                else "open-loop runs only" if opened else "no non-privileged closed-loop run to rank")
    ranks = {closed[i]: (rk.rank[i] if rk else None, rk.rank_label(i) if rk else DASH) for i in range(len(sub))}
    notes = (note, PRIVILEGED_NOTE) if priv else (note,)
    return ranks, [closed[i] for i in order] + opened, priv, notes


def _reported_rows(table: str) -> list[ReportedResult]:
    return load_reported(table)


_UNRANKED = (None, DASH)
"""(rank, rank label) of a row without a rank."""


def _sota_row(r: ModelResult, rank: tuple[int | None, str]) -> tuple[tuple[str, ...], dict]:
    """(cells, record) of one measured result in the headline table; ``rank`` = (rank, label)."""
    rec = {"rank": rank[0], "model": r.label, "kind": "measured", "privileged": r.privileged,
           "sr": r.metric("sr"), "sr_ci95": r.ci95("sr"), "spl": r.metric("spl"),
           "spl_ci95": r.ci95("spl"), "collision_rate": r.metric("collision_rate"),
           "collision_rate_ci95": r.ci95("collision_rate"), "episodes": r.n_episodes,
           "rules_version": r.rules_version, "rules_hash": r.rules_hash,
           "dataset_fingerprint": r.dataset_fingerprint, "track": r.track, "source": str(r.path)}
    cells = (rank[1], r.label, "measured", fmt_ci(r.metric("sr"), r.ci95("sr"), pct=True),
             fmt_ci(r.metric("spl"), r.ci95("spl")), fmt_ci(r.metric("collision_rate"), r.ci95("collision_rate")),
             str(r.n_episodes), rules_cell(r), dataset_cell(r), "mdnex evaluate")
    return cells, rec


def _reported_row(rep: ReportedResult) -> tuple[tuple[str, ...], dict]:
    """(cells, record) of one published (registry) result: never ranked, never privileged."""
    rec = {"rank": None, "model": rep.model, "kind": "reported", "privileged": False, "sr": rep.sr,
           "sr_ci95": None, "spl": rep.spl, "spl_ci95": None, "collision_rate": rep.collision_rate,
           "collision_rate_ci95": None, "episodes": None, "rules_version": None,
           "rules_hash": None, "dataset_fingerprint": None, "track": None,
           "source": f"{rep.measured_by}; {rep.citation.url}"}
    cells = (DASH, rep.model, "reported", fmt_value(rep.sr, pct=True), fmt_value(rep.spl),
             fmt_value(rep.collision_rate), DASH, DASH, "paper", f"{rep.measured_by}, {rep.citation.short()}")
    return cells, rec


def sota_tables(results: list[ModelResult], with_reported: bool = True, refuse_mixed: bool = False,
                title: str = "MD-NEX Outdoor-Driving") -> list[Table]:
    """Headline table(s): SR, SPL, Collision Rate with 95% CIs; reported rows beside measured,
    then the privileged (oracle) rows in their own, unranked section."""
    groups = group_compatible([r for r in results if not r.open_loop_only])
    _check_mixed(groups, refuse_mixed)
    several = _several_tracks(groups)
    cols = ("Rank", "Model", "Kind", "SR % [95% CI]", "SPL [95% CI]", "Collision rate [95% CI]",
            "Episodes", "Rules", "Dataset", "Source")
    tables = []
    reported = _reported_rows("sota") if with_reported else []
    for g in groups or [[]]:
        ranks, order, priv, group_notes = _ranked(g) if g else ({}, [], [], ())
        notes = list(group_notes)
        rows = ([_sota_row(g[i], ranks[i]) for i in order] + [_reported_row(rep) for rep in reported]
                + [_sota_row(g[i], _UNRANKED) for i in priv])  # the privileged section closes the table
        cells, recs = tuple(c for c, _ in rows), tuple(rec for _, rec in rows)
        if reported:
            notes.append("reported rows are published numbers (not measured by mdnex, other rules and data); "
                         "they are never ranked against measured rows")
        tables.append(Table(_group_title(title, g, len(groups) > 1, several) if g else title, cols, cells,
                            recs, tuple(notes), "sota", _group_meta(g) if g else {}))
    return tables


def full_tables(results: list[ModelResult], refuse_mixed: bool = False,
                title: str = "MD-NEX Outdoor-Driving, all metrics") -> list[Table]:
    """Every measured metric: headline with CIs, per-infraction rates, open-loop, explanation, latency, params;
    privileged (oracle) rows last, in their own unranked section."""
    groups = group_compatible(results)
    _check_mixed(groups, refuse_mixed)
    several = _several_tracks(groups)
    tables = []
    for g in groups:
        ranks, order, priv, notes = _ranked(g)
        infr = sorted({k for r in g for k in r.infraction_rates()})
        subrates = [k for k in _SUBRATES if any(k in r.summary.metrics for r in g)]
        extras = [extra_metrics(r) for r in g]
        fam_keys = {fam: sorted({k for e in extras for k in e[fam]}) for fam, _ in _FAMILIES}
        cols = ["Rank", "Model", "SR % [95% CI]", "SPL [95% CI]", "Collision rate [95% CI]"]
        cols += [f"{_SUBRATES[k]} [95% CI]" for k in subrates]
        cols += [f"{k} rate" for k in infr]
        for fam, _ in _FAMILIES:
            cols += fam_keys[fam]
        cols += ["Episodes", "Rules", "Dataset"]
        cells, recs = [], []
        for i in order + priv:
            r, e = g[i], extras[i]
            rates = r.infraction_rates()
            row = [ranks.get(i, _UNRANKED)[1], r.label, fmt_ci(r.metric("sr"), r.ci95("sr"), pct=True),
                   fmt_ci(r.metric("spl"), r.ci95("spl")),
                   fmt_ci(r.metric("collision_rate"), r.ci95("collision_rate"))]
            rec = {"rank": ranks.get(i, _UNRANKED)[0], "model": r.label,
                   "kind": "measured (open-loop)" if r.open_loop_only else "measured", "privileged": r.privileged,
                   "sr": r.metric("sr"), "sr_ci95": r.ci95("sr"), "spl": r.metric("spl"),
                   "spl_ci95": r.ci95("spl"), "collision_rate": r.metric("collision_rate"),
                   "collision_rate_ci95": r.ci95("collision_rate")}
            for k in subrates:
                row.append(fmt_ci(r.metric(k), r.ci95(k)))
                rec[k], rec[f"{k}_ci95"] = r.metric(k), r.ci95(k)
            for k in infr:
                row.append(fmt_value(rates.get(k)))
                rec[f"infractions.{k}"] = rates.get(k)
            for fam, _ in _FAMILIES:
                for k in fam_keys[fam]:
                    v = e[fam].get(k)
                    row.append(DASH if v is None else (f"{int(v):,}" if fam == "params" else f"{v:.4g}"))
                    rec[k] = v
            row += [str(r.n_episodes), rules_cell(r), dataset_cell(r)]
            rec.update(episodes=r.n_episodes, rules_version=r.rules_version, rules_hash=r.rules_hash,
                       dataset_fingerprint=r.dataset_fingerprint, track=r.track, source=str(r.path))
            cells.append(tuple(row))
            recs.append(rec)
        tables.append(Table(_group_title(title, g, len(groups) > 1, several), tuple(cols), tuple(cells),
                            tuple(recs), notes, "full", _group_meta(g)))
    return tables


def ablation_table(results: list[ModelResult], refuse_mixed: bool = False,
                   title: str = "XYZ-Drive ablations (Table 1)") -> list[Table]:
    """Measured SR / SPL / delta SR per ablation id beside the reported Table 1 values.

    Measured results are matched by their ablation id (``ablation.json`` sidecar); delta SR
    is measured SR minus the measured ``Full`` row, with a paired bootstrap 95% CI.
    """
    tagged = [r for r in results if r.ablation and not r.open_loop_only]
    groups = group_compatible(tagged) if tagged else [[]]
    _check_mixed([g for g in groups if g], refuse_mixed)
    several = _several_tracks(groups)
    reported = _reported_rows("ablations")
    tables = []
    cols = ("ID", "Change vs. full model", "SR % (reported)", "SPL (reported)", "ΔSR pp (reported)",
            "SR % measured [95% CI]", "SPL measured [95% CI]", "ΔSR pp measured [95% CI]", "Episodes",
            "Rules", "Dataset")
    for g in groups:
        by_id = {str(r.ablation["id"]).lower(): r for r in g}
        full = by_id.get("full")
        ids = [rep.id for rep in reported] + sorted({str(r.ablation["id"]) for r in g} -
                                                    {rep.id for rep in reported}, key=str.lower)
        cells, recs = [], []
        for aid in ids:
            rep = next((x for x in reported if x.id == aid), None)
            m = by_id.get(aid.lower())
            delta = None
            if m is not None and full is not None and m is not full and len(m.outcomes) and len(full.outcomes):
                common = sorted(set(m.outcomes["episode_id"]) & set(full.outcomes["episode_id"]))
                if common:
                    a = m.outcomes.set_index("episode_id").loc[common]
                    b = full.outcomes.set_index("episode_id").loc[common]
                    logs = a["log_id"].astype(str).to_numpy()
                    logs = np.where(logs == "", np.asarray(common, dtype=object), logs)
                    delta = paired_mean_diff(a["success"].to_numpy(float), b["success"].to_numpy(float), logs)
            change = rep.change if rep else (m.ablation.get("label", "") if m else "")
            rec = {"id": aid, "change": change,
                   "sr_reported": rep.sr if rep else None, "spl_reported": rep.spl if rep else None,
                   "delta_sr_pp_reported": rep.delta_sr_pp if rep else None,
                   "sr_measured": m.metric("sr") if m else None, "sr_measured_ci95": m.ci95("sr") if m else None,
                   "spl_measured": m.metric("spl") if m else None,
                   "spl_measured_ci95": m.ci95("spl") if m else None,
                   "delta_sr_pp_measured": 100 * delta.delta if delta else None,
                   "delta_sr_pp_measured_ci95": (100 * delta.ci95[0], 100 * delta.ci95[1]) if delta else None,
                   "episodes": m.n_episodes if m else None,
                   "rules_version": m.rules_version if m else None,
                   "dataset_fingerprint": m.dataset_fingerprint if m else None}
            cells.append((aid, change, fmt_value(rep.sr, pct=True) if rep else DASH,
                          fmt_value(rep.spl, digits=2) if rep else DASH,
                          (DASH if rep.delta_sr_pp is None else f"{rep.delta_sr_pp:+.0f}") if rep else DASH,
                          fmt_ci(m.metric("sr"), m.ci95("sr"), pct=True) if m else "not run",
                          fmt_ci(m.metric("spl"), m.ci95("spl")) if m else DASH,
                          (f"{100 * delta.delta:+.1f} [{100 * delta.ci95[0]:+.1f}, {100 * delta.ci95[1]:+.1f}]"
                           if delta else DASH),
                          str(m.n_episodes) if m else DASH, rules_cell(m) if m else DASH,
                          dataset_cell(m) if m else DASH))
            recs.append(rec)
        notes = ("reported columns: XYZ-Drive paper Table 1 (arXiv 2507.23064), not measured by mdnex",
                 "measured columns: the tiny configuration trained and evaluated by mdnex ablate; "
                 "ΔSR is paired (same episodes) against the measured Full row")
        t = _group_title(title, g, len(groups) > 1, several) if g else title
        tables.append(Table(t, cols, tuple(cells), tuple(recs), notes, "ablations",
                            {"rules_version": g[0].rules_version, "dataset_fingerprint": g[0].dataset_fingerprint}
                            if g else {}))
    return tables


EXPLANATION_COLUMNS = ("Model", "Dataset", "Split", "Episodes", "Explained steps", "With reference", "BLEU-4",
                       "ROUGE-L", "CIDEr-lite", "Consistency")


def explanation_table(results: list[ModelResult]) -> list[Table]:
    """Explanation scores of open-loop runs (``summary.json["explanations"]``, :mod:`mdnex.metrics.explain`):
    BLEU-4 / ROUGE-L / CIDEr-lite against the reference explanations covering each queried frame, and the
    share of explanations whose stated manoeuvre matches the logged one. ``[]`` when no run explained."""
    cells, recs = [], []
    for r in results:
        e = r.summary.explanations or {}
        if not e.get("steps"):
            continue
        rec = {"model": r.label, "dataset_fingerprint": r.dataset_fingerprint, "split": r.summary.split,
               "episodes": r.summary.episodes_ok, "steps": int(e["steps"]),
               "n_with_reference": int(e.get("n_with_reference") or 0),
               **{k: _num(e.get(k)) for k in ("bleu4", "rouge_l", "cider_lite", "consistency")}}
        recs.append(rec)
        cells.append((r.label, dataset_cell(r), str(r.summary.split or "all"), str(rec["episodes"] or 0),
                      str(rec["steps"]), str(rec["n_with_reference"]),
                      *(fmt_value(rec[k]) for k in ("bleu4", "rouge_l", "cider_lite", "consistency"))))
    if not recs:
        return []
    return [Table("Explanations (open loop, measured)", EXPLANATION_COLUMNS, tuple(cells), tuple(recs),
                  ("BLEU-4 / ROUGE-L / CIDEr-lite against the human (or, for synthetic clips, the generated) "
                   "explanations covering each queried frame; consistency: share of explanations whose stated "
                   "manoeuvre matches what the logged ego did over the next 2 s",), "explanations")]


def build_tables(results: list[ModelResult], kind: str = "sota", refuse_mixed: bool = False) -> list[Table]:
    if kind == "sota":
        return sota_tables(results, refuse_mixed=refuse_mixed)
    if kind == "full":
        return full_tables(results, refuse_mixed=refuse_mixed)
    if kind == "ablations":
        return ablation_table(results, refuse_mixed=refuse_mixed)
    raise MdnexError("leaderboard", f"unknown table {kind!r}; choose one of {', '.join(TABLE_KINDS)}")


# --- renderers ---------------------------------------------------------------------------

def _md_escape(s: str) -> str:
    return s.replace("|", "\\|").replace("\n", " ")


def _md_rows(columns: tuple[str, ...], rows: list[tuple[str, ...]]) -> list[str]:
    """A Markdown header line, its rule and one line per row."""
    return (["| " + " | ".join(_md_escape(c) for c in columns) + " |", "|" + "|".join("---" for _ in columns) + "|"]
            + ["| " + " | ".join(_md_escape(c) for c in row) + " |" for row in rows])


def render_md(tables: list[Table]) -> str:
    """Markdown: one ``###`` table per Table; a non-main section follows as a ``####`` table."""
    out = []
    for t in tables:
        out.append(f"### {t.title}\n")
        for k, (heading, idx) in enumerate(t.sections()):
            if heading:
                out += ([""] if k else []) + [f"#### {_md_escape(heading)}\n"]
            out += _md_rows(t.columns, [t.cells[i] for i in idx])
        if not t.cells:
            out += _md_rows(t.columns, [])
        out += [""] + [f"- {n}" for n in t.notes] + [""]
    return "\n".join(out)


_LATEX_MAP = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
              "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}", "—": "--",
              "Δ": r"$\Delta$"}


def latex_escape(s: str) -> str:
    return "".join(_LATEX_MAP.get(ch, ch) for ch in s)


def render_latex(tables: list[Table]) -> str:
    out = []
    for t in tables:
        out += [r"\begin{table}[t]", r"\centering", rf"\caption{{{latex_escape(t.title)}}}",
                r"\begin{tabular}{" + "l" * len(t.columns) + "}", r"\hline",
                " & ".join(latex_escape(c) for c in t.columns) + r" \\", r"\hline"]
        for k, (heading, idx) in enumerate(t.sections()):
            if heading:
                out += ([r"\hline"] if k else []) + [
                    rf"\multicolumn{{{len(t.columns)}}}{{l}}{{\textit{{{latex_escape(heading)}}}}} \\", r"\hline"]
            out += [" & ".join(latex_escape(c) for c in t.cells[i]) + r" \\" for i in idx]
        out += [r"\hline", r"\end{tabular}"]
        out += [rf"\par\footnotesize {latex_escape(n)}" for n in t.notes]
        out += [r"\end{table}", ""]
    return "\n".join(out)


def _csv_value(v):
    if isinstance(v, (list, tuple)):
        return ";".join("" if x is None else f"{x}" for x in v)
    return "" if v is None else v


def render_csv(tables: list[Table]) -> str:
    """One line per row; ``section`` is ``main`` or ``privileged`` (the unranked oracle section)."""
    keys: list[str] = ["table", "section"]
    for t in tables:
        for rec in t.records:
            keys += [k for k in rec if k not in keys]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys, lineterminator="\n")
    w.writeheader()
    for t in tables:
        for heading, idx in t.sections():
            for i in idx:
                w.writerow({"table": t.title, "section": "privileged" if heading else "main",
                            **{k: _csv_value(v) for k, v in t.records[i].items()}})
    return buf.getvalue()


def render_json(tables: list[Table]) -> str:
    return json.dumps([{"title": t.title, "kind": t.kind, "meta": t.meta, "columns": list(t.columns),
                        "rows": list(t.records), "notes": list(t.notes)} for t in tables],
                      indent=2, default=lambda o: o.item() if isinstance(o, np.generic) else str(o))


def table_html(t: Table) -> str:
    """One table as an HTML fragment; reported rows carry class ``reported``; the privileged
    rows form a ``<tbody class="privileged">`` opened by a ``tr.section`` heading row."""
    kind_col = t.columns.index("Kind") if "Kind" in t.columns else None
    h = [f'<div class="wrap"><table class="lb {t.kind}"><caption>{html.escape(t.title)}</caption><thead><tr>']
    h += [f"<th>{html.escape(c)}</th>" for c in t.columns]
    h.append("</tr></thead>")
    for heading, idx in t.sections() or [(None, [])]:
        if heading:
            h.append(f'<tbody class="privileged"><tr class="section"><th colspan="{len(t.columns)}">'
                     f"{html.escape(heading)}</th></tr>")
        else:
            h.append("<tbody>")
        for row in (t.cells[i] for i in idx):
            cls = ("privileged" if heading else
                   "reported" if kind_col is not None and row[kind_col] == "reported" else "")
            h.append((f'<tr class="{cls}">' if cls else "<tr>")
                     + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>")
        h.append("</tbody>")
    h.append("</table></div>")
    if t.notes:
        h.append('<ul class="notes">' + "".join(f"<li>{html.escape(n)}</li>" for n in t.notes) + "</ul>")
    return "".join(h)


def render_html(tables: list[Table]) -> str:
    body = "\n".join(table_html(t) for t in tables)
    return ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>mdnex leaderboard</title>"
            "<style>table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #999;padding:3px 6px}"
            "tr.reported{font-style:italic;background:#f3f3f3}tr.section th{text-align:left;background:#fff3d6}"
            "tr.privileged{background:#fffaf0}</style></head><body>"
            f"{body}</body></html>\n")


RENDERERS = {"md": render_md, "latex": render_latex, "csv": render_csv, "html": render_html, "json": render_json}


def render(tables: list[Table], fmt: str) -> str:
    if fmt not in RENDERERS:
        raise MdnexError("leaderboard", f"unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")
    return RENDERERS[fmt](tables)
