"""The static HTML report: tables, charts and a failure browser, in one self-contained folder.

Layout::

    REPORT/
      index.html            tables (SOTA with reported rows, all metrics, per scenario type,
                            ablations), charts
      failures.html         failure browser: per failed episode, model vs expert path over the
                            map with the infraction marked, camera + BEV at that moment, and the
                            model's explanation there; a scenario-type filter (plain JS) when
                            the dataset is given
      img/*.png             charts
      failures/<model>/     per-episode trajectory PNG, camera JPEG, BEV PNG

Every file is relative to the folder; no network access is needed to view it.
"""

from __future__ import annotations

import functools
import html
import re
import string
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from mdnex import constants as C
from mdnex.errors import MdnexError
from mdnex.geometry.boxes import box_corners, rear_axle_to_box
from mdnex.io.atomic import write_bytes_atomic
from mdnex.io.reader import Dataset
from mdnex.leaderboard import plots
from mdnex.leaderboard.reported import load_reported
from mdnex.leaderboard.results import ModelResult, group_compatible
from mdnex.leaderboard.scenarios import INTERACTIVE, row_order, scenario_labels, scenario_tables
from mdnex.leaderboard.tables import Table, ablation_table, fmt_value, full_tables, sota_tables, table_html
from mdnex.metrics.config import MAJOR
from mdnex.metrics.outcome import EpisodeOutcome
from mdnex.raster.region import RegionRaster
from mdnex.sim.reactive import AgentMode

MAX_FAILURES_PER_MODEL = 12
SCENARIO_FILTER_ID = "scenario-filter"
"""``id`` of the failure browser's scenario-type ``<select>``."""


def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", s).strip("_") or "model"


def _mixed_agents(results: list[ModelResult]) -> bool:
    return len({r.agents for r in results}) > 1


def _name(r: ModelResult, mixed: bool) -> str:
    """The model's label, with its agent mode where the report holds several."""
    return f"{r.label} ({r.agents} agents)" if mixed else r.label


def _key(r: ModelResult) -> str:
    """File-name key of a result: its label, plus the agent mode unless the agents replay their logs."""
    return _slug(r.label if r.agents == AgentMode.LOG else f"{r.label}-{r.agents}")


@functools.cache
def _template(name: str) -> str:
    """Text of ``templates/<name>``, shipped with the package and read once."""
    return resources.files("mdnex.leaderboard").joinpath("templates").joinpath(name).read_text(encoding="utf-8")


def _page(title: str, body: str) -> str:
    """A report page: ``templates/page.html`` with the title, the stylesheet ``templates/report.css``
    inlined (the folder stays self-contained) and the body."""
    return string.Template(_template("page.html")).substitute(
        title=html.escape(title), css=_template("report.css").rstrip("\n"), body=body)


@dataclass(frozen=True)
class ReportPaths:
    index: Path
    failures: Path
    images: tuple[Path, ...]

    def __post_init__(self) -> None:
        if self.index.suffix != ".html":
            raise ValueError("ReportPaths.index must be an .html file")


# --- charts ----------------------------------------------------------------------------------

def _per_source(r: ModelResult, sources: dict[str, str]) -> dict[str, float]:
    o = r.outcomes
    if not len(o):
        return {}
    src = o["source"].where(o["source"] != "", o["episode_id"].map(lambda e: sources.get(e, "")))
    src = src.replace("", "unknown")
    return o.groupby(src)["success"].mean().astype(float).to_dict()


def per_source_table(results: list[ModelResult], sources: dict[str, str]) -> Table:
    """SR, SPL and collision share per (model, source) from the per-episode outcomes; privileged
    (oracle) models last, in their own section."""
    cells, recs = [], []
    mixed = _mixed_agents(results)
    for r in sorted(results, key=lambda x: x.privileged):
        o = r.outcomes
        if not len(o):
            continue
        src = o["source"].where(o["source"] != "", o["episode_id"].map(lambda e: sources.get(e, "")))
        for name, g in o.groupby(src.replace("", "unknown")):
            coll = g["collision"].astype(float)
            rec = {"model": r.label, "agents": r.agents, "privileged": r.privileged, "source": name,
                   "episodes": len(g),
                   "sr": float(g["success"].mean()),
                   "spl": float(g["spl"].mean()) if g["spl"].notna().any() else None,
                   "collision_rate": float(coll.mean()) if coll.notna().any() else None}
            recs.append(rec)
            cells.append((_name(r, mixed), str(name), str(len(g)), fmt_value(rec["sr"], pct=True),
                          fmt_value(rec["spl"]),
                          fmt_value(rec["collision_rate"])))
    return Table("Results per source (measured)", ("Model", "Source", "Episodes", "SR %", "SPL", "Collision rate"),
                 tuple(cells), tuple(recs), ("per-episode means; CIs omitted for the small per-source samples",),
                 "per_source")


def _charts(results: list[ModelResult], out: Path, sources: dict[str, str]) -> list[tuple[str, Path]]:
    labels = [r.label for r in results]
    rep = {x.model: x for x in load_reported("sota")}
    charts = []
    for key, title in (("sr", "Success rate"), ("spl", "SPL"), ("collision_rate", "Collision rate")):
        reported = {m: getattr(x, key) for m, x in rep.items() if getattr(x, key) is not None}
        vals, cis = [r.metric(key) for r in results], [r.ci95(key) for r in results]
        ymax = 1.0
        if key == "collision_rate":  # rates are small: zoom so the bars stay readable
            top = max(vals + [c[1] for c in cis if c] + list(reported.values()) + [0.04])
            ymax = float(min(1.0, np.ceil(top * 1.2 / 0.05) * 0.05))
        img = plots.bar_chart(labels, vals, cis, f"{title} (95% CI); grey hatched = reported",
                              reported=reported, ymax=ymax)
        p = out / "img" / f"{key}.png"
        plots.write_png(p, img)
        charts.append((f"{title} per model", p))
    names = sorted({k for r in results for k in r.infraction_rates()})
    if names:
        img = plots.grouped_bars(names, {r.label: [r.infraction_rates().get(k) for k in names] for r in results},
                                 "Episodes with each infraction (rate)")
        p = out / "img" / "infractions.png"
        plots.write_png(p, img)
        charts.append(("Per-infraction breakdown", p))
    per_src = {r.label: _per_source(r, sources) for r in results}
    srcs = sorted({s for d in per_src.values() for s in d})
    if srcs:
        img = plots.grouped_bars(srcs, {m: [d.get(s) for s in srcs] for m, d in per_src.items()},
                                 "Success rate per source", ymax=1.0)
        p = out / "img" / "per_source_sr.png"
        plots.write_png(p, img)
        charts.append(("Per-source success rate", p))
    return charts


# --- failure browser -------------------------------------------------------------------------

def _step_index(traj: pd.DataFrame, frame: int | None) -> int:
    """Row of the trajectory at the infraction's logged frame (``frame_index``), else its last row."""
    if frame is None:
        return len(traj) - 1
    return int(np.argmin(np.abs(traj["frame_index"].to_numpy(float) - frame)))


@dataclass(frozen=True)
class _Moment:
    """What a failure card shows: the episode's first major infraction (else its first, else its
    termination), at logged frame ``frame`` and ``time_s`` [s] (None for a termination)."""

    name: str
    frame: int | None
    time_s: float | None
    agent_id: str | None


def _failure_moment(outcome: EpisodeOutcome) -> _Moment:
    shown = [i for i in outcome.infractions if i.severity == MAJOR] or list(outcome.infractions)
    if not shown:
        return _Moment(outcome.termination, None, None, None)
    return _Moment(shown[0].name, int(shown[0].step), float(shown[0].time_s), shown[0].agent_id)


def _explanation_at(traj: pd.DataFrame | None, row: int) -> str:
    if traj is None:
        return ""
    ex = traj["explanation"].iloc[: row + 1]
    ex = ex[ex.notna() & (ex.astype(str) != "")]
    return str(ex.iloc[-1]) if len(ex) else ""


def _bev_at(ep, frame: int, pose: tuple[float, float, float] | None) -> np.ndarray | None:
    """BEV at the simulated pose from the region raster, else the stored crop at the logged pose."""
    if pose is not None:
        try:
            arrays = ep.region()
            if arrays is not None:
                return RegionRaster.from_arrays(arrays).crop(*pose)
        except (ImportError, ValueError, KeyError, TypeError, MdnexError):
            pass  # no usable region raster: fall back to the logged-pose crop
    crops = ep.bev([frame])
    return crops[0] if len(crops) else None


def _agent_boxes(ep, frame: int, agent_id) -> list[tuple[np.ndarray, bool]]:
    """Logged agent boxes at ``frame`` (box centres), flagged when they are the infraction's agent."""
    try:
        ag = ep.agents(["frame_index", "track_id", "x_m", "y_m", "yaw_rad", "length_m", "width_m", "valid"])
    except (MdnexError, OSError, KeyError):
        return []
    ag = ag[(ag["frame_index"] == frame) & ag["valid"].fillna(True).astype(bool)]
    return [(box_corners(a.x_m, a.y_m, a.yaw_rad, a.length_m, a.width_m),
             agent_id is not None and str(a.track_id) == str(agent_id)) for a in ag.itertuples()]


def _failure_card(r: ModelResult, eid: str, ds, out: Path, rel_dir: str, scenario: str | None = None,
                  name_shown: str | None = None) -> str:
    rec = r.episode_record(eid)
    inf = _failure_moment(rec.outcome)
    frame, t = inf.frame, inf.time_s
    traj = r.trajectory(eid)
    model_xy, pose, row = None, None, 0
    if traj is not None and len(traj):
        row = _step_index(traj, frame)
        model_xy = traj[["x_m", "y_m"]].to_numpy(float)
        pose = (float(model_xy[row, 0]), float(model_xy[row, 1]), float(traj["yaw_rad"].iloc[row]))
        if frame is None:
            frame = int(traj["frame_index"].iloc[row])
    frame = 0 if frame is None else frame
    name = inf.name
    expl = _explanation_at(traj, row)
    imgs, notes = [], []
    ep = None
    if ds is not None:
        try:
            ep = ds.episode(eid)
        except MdnexError as e:
            notes.append(str(e))
    expert_xy, map_df = None, None
    if ep is not None:
        fr = ep.frames(["frame_index", "x_m", "y_m"])
        expert_xy = fr[["x_m", "y_m"]].to_numpy(float)
        try:
            map_df = ep.map_geometries()
        except (MdnexError, OSError) as e:
            notes.append(f"map unavailable: {e}")
    marks = [(pose[0], pose[1], name)] if pose else []
    box = None
    if pose and ep is not None:
        m = ep.meta
        box = box_corners(*rear_axle_to_box(*pose, float(m["rear_axle_to_center_m"])), pose[2],
                          float(m["vehicle_length_m"]), float(m["vehicle_width_m"]))
    agents = _agent_boxes(ep, frame, inf.agent_id) if ep is not None else []
    traj_png = out / f"{_slug(eid)}_traj.png"
    plots.write_png(traj_png, plots.trajectory_figure(map_df, expert_xy, model_xy, marks,
                                                      title=f"{eid} ({name_shown or r.label})", ego_box=box,
                                                      agent_boxes=agents))
    imgs.append((f"{rel_dir}/{traj_png.name}", "model vs expert path, infraction marked"))
    if ep is not None:
        jpegs = ep.camera_jpeg()
        if jpegs:
            keys = np.array(sorted(jpegs))
            earlier = keys[keys <= frame]
            k = int(earlier[-1] if len(earlier) else keys[0])
            img = cv2.imdecode(np.frombuffer(jpegs[k], np.uint8), cv2.IMREAD_COLOR)
            if img is not None:
                ok, buf = cv2.imencode(".jpg", plots.thumbnail(img, 400), [cv2.IMWRITE_JPEG_QUALITY, 85])
                cam = out / f"{_slug(eid)}_cam.jpg"
                write_bytes_atomic(cam, buf.tobytes())
                imgs.append((f"{rel_dir}/{cam.name}", f"camera, logged frame {k}"))
        bev = _bev_at(ep, frame, pose)
        if bev is not None and bev.size:
            p = out / f"{_slug(eid)}_bev.png"
            plots.write_png(p, plots.thumbnail(plots.colorize_bev(bev), 256))
            imgs.append((f"{rel_dir}/{p.name}", "BEV at the infraction" + (" (simulated pose)" if pose else "")))
    when = f"frame {frame}" + (f", t = {t:.1f} s" if t is not None else "")
    agent = f", agent {inf.agent_id}" if inf.agent_id else ""
    attrs = ""
    if scenario is not None:
        attrs = (f" data-scenario='{html.escape(scenario)}'"
                 f" data-interactive='{1 if scenario in C.SCENARIO_TYPES else 0}'")
    tag = f" <span class='scen'>{html.escape(scenario)}</span>" if scenario is not None else ""
    body = [f"<div class='fail' id='{html.escape(_key(r))}-{html.escape(_slug(eid))}'{attrs}>",
            f"<h3>{html.escape(eid)} <span class='badge'>{html.escape(name)}</span>{tag}</h3>",
            f"<p>model {html.escape(name_shown or r.label)}; {html.escape(when + agent)}; termination "
            f"{html.escape(rec.outcome.termination)}"
            + (f"; {html.escape(rec.reason)}" if rec.reason else "") + "</p>",
            f"<p class='expl'>model explanation: {html.escape(expl) if expl else '(none given)'}</p>"]
    body += [f"<img src='{html.escape(src)}' alt='{html.escape(alt)}' title='{html.escape(alt)}'>"
             for src, alt in imgs]
    body += [f"<p class='notes'>{html.escape(n)}</p>" for n in notes]
    body.append("</div>")
    return "\n".join(body)


def _spread(failed: list[str], scenarios: dict[str, str] | None, k: int) -> list[str]:
    """At most ``k`` of the failed episodes: the first ones, or with scenario labels, taken in turn from
    each scenario type (the filter then finds every type that failed); episode order kept."""
    if len(failed) <= k or not scenarios:
        return failed[:k]
    queues: dict[str, list[str]] = {}
    for e in failed:
        queues.setdefault(scenarios.get(e, C.SCENARIO_UNLABELLED), []).append(e)
    order = [s for s in row_order(queues) if s in queues]
    pick: set[str] = set()
    while len(pick) < k:
        for s in order:
            if queues[s] and len(pick) < k:
                pick.add(queues[s].pop(0))
    return [e for e in failed if e in pick]


def _scenario_filter(shown: list[str]) -> tuple[str, str]:
    """The failure browser's scenario-type ``<select>`` over the cards' scenarios (counts in brackets),
    and the script that hides the other cards."""
    counts = {s: shown.count(s) for s in set(shown)}
    n_int = sum(n for s, n in counts.items() if s in C.SCENARIO_TYPES)
    opts = [f"<option value=''>all scenario types ({len(shown)})</option>"]
    if n_int:
        opts.append(f"<option value='{INTERACTIVE}'>{INTERACTIVE}: any interactive type ({n_int})</option>")
    opts += [f"<option value='{html.escape(s)}'>{html.escape(s)} ({counts[s]})</option>"
             for s in row_order(counts) if s in counts]
    script = (f"(function(){{var s=document.getElementById('{SCENARIO_FILTER_ID}');"
              "var c=document.getElementById('scenario-shown');"
              "function apply(){var v=s.value,n=0;"
              "document.querySelectorAll('div.fail').forEach(function(d){"
              "var sc=d.getAttribute('data-scenario');"
              f"var ok=!v||sc===v||(v==='{INTERACTIVE}'&&d.getAttribute('data-interactive')==='1');"
              "d.style.display=ok?'':'none';if(ok){n++;}});c.textContent=n+' shown';}"
              "s.addEventListener('change',apply);apply();})();")
    return (f"<p class='filter'><label for='{SCENARIO_FILTER_ID}'>scenario type </label>"
            f"<select id='{SCENARIO_FILTER_ID}'>{''.join(opts)}</select> <span id='scenario-shown'></span></p>",
            f"<script>{script}</script>")


def _failure_page(results: list[ModelResult], ds, out: Path, max_per_model: int,
                  scenarios: dict[str, str] | None = None) -> tuple[str, int]:
    """Failure cards of every closed-loop result; ``scenarios`` (episode id -> scenario type of the
    dataset, for the results of its fingerprint) adds the scenario filter."""
    parts, count, shown = [], 0, []
    closed = [x for x in results if not x.open_loop_only]
    mixed = _mixed_agents(closed)
    for r in closed:
        o = r.outcomes
        failed = o.loc[~o["success"].astype(bool), "episode_id"].tolist() if len(o) else []
        labels = scenarios if scenarios and (ds is None or r.dataset_fingerprint == ds.fingerprint) else None
        name = _name(r, mixed)
        parts.append(f"<h2>{html.escape(name)}: {len(failed)} failed of {len(o)} episodes</h2>")
        if len(failed) > max_per_model:
            parts.append(f"<p>showing {max_per_model}" + (", taken in turn from each scenario type</p>" if labels
                                                          else ": the first ones</p>"))
        rel = f"failures/{_key(r)}"
        for eid in _spread(failed, labels, max_per_model):
            scen = labels.get(eid, C.SCENARIO_UNLABELLED) if labels else None
            parts.append(_failure_card(r, eid, ds, out / rel, rel, scen, name))
            count += 1
            if scen is not None:
                shown.append(scen)
    if shown:
        select, script = _scenario_filter(shown)
        parts = [select, *parts, script]
    return "\n".join(parts), count


def write_report(results: list[ModelResult], out_dir: str | Path, data: str | Path | None = None,
                 title: str = "MD-NEX Outdoor-Driving report", intro: str = "",
                 max_failures_per_model: int = MAX_FAILURES_PER_MODEL, stages: list[dict] | None = None,
                 extra: Sequence[Table] = ()) -> ReportPaths:
    """Write the report folder; ``data`` (the evaluated dataset) enables map, camera and BEV views;
    ``extra`` tables (e.g. the explanation scores) follow the per-scenario tables."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not results:
        raise MdnexError(out, "no results to report")
    ds = None
    if data is not None:
        ds = Dataset(data)
    sources = dict(zip(ds.episodes["episode_id"], ds.episodes["source"])) if ds is not None else {}
    labels = scenario_labels(ds.episodes) if ds is not None else None
    scenarios = dict(zip(labels["episode_id"], labels["scenario"])) if labels is not None else None
    body = [f"<p>{html.escape(intro)}</p>" if intro else "",
            "<p><a href='failures.html'>failure browser</a></p>", "<h2>Leaderboard</h2>"]
    body += [table_html(t) for t in sota_tables(results)]
    body.append("<h2>All metrics</h2>")
    body += [table_html(t) for t in full_tables(results)]
    body.append("<h2>Per source</h2>")
    body.append(table_html(per_source_table(results, sources)))
    body.append("<h2>Per scenario</h2>")
    same = [r for r in results if not r.open_loop_only and ds is not None and r.dataset_fingerprint == ds.fingerprint]
    if same:
        body += [table_html(t) for t in scenario_tables(same, {ds.fingerprint: labels})]
        if len(same) < len([r for r in results if not r.open_loop_only]):
            body.append("<p class='notes'>results on another dataset than the one given have no per-scenario "
                        "table</p>")
    else:
        body.append("<p class='notes'>per-scenario results need the evaluated dataset (its episodes table "
                    "holds the scenario types)</p>")
    for t in extra:
        body += [f"<h2>{html.escape(t.title)}</h2>", table_html(t)]
    if any(r.ablation for r in results):
        body.append("<h2>Ablations</h2>")
        body += [table_html(t) for t in ablation_table(results)]
    images = []
    for gi, g in enumerate(group_compatible([r for r in results if not r.open_loop_only])):
        sub = out if gi == 0 else out / f"group{gi}"
        charts = _charts(g, sub, sources)
        body.append(f"<h2>Charts{'' if gi == 0 else f' (group {gi + 1})'}</h2><div class='charts'>")
        for cap, p in charts:
            rel = p.relative_to(out).as_posix()
            body.append(f"<figure style='display:inline-block'><img src='{rel}' alt='{html.escape(cap)}'>"
                        f"<figcaption>{html.escape(cap)}</figcaption></figure>")
            images.append(p)
        body.append("</div>")
    if stages:
        body.append("<h2>Pipeline stages</h2><table class='stages'><thead><tr><th>stage</th><th>wall s</th>"
                    "<th>peak RSS MB</th><th>status</th><th>note</th></tr></thead><tbody>")
        for s in stages:
            body.append(f"<tr><td>{html.escape(str(s.get('name')))}</td><td>{s.get('wall_s', 0):.1f}</td>"
                        f"<td>{s.get('peak_rss_mb', 0):.0f}</td><td>{html.escape(str(s.get('status', '')))}</td>"
                        f"<td>{html.escape(str(s.get('warning') or s.get('error') or ''))}</td></tr>")
        body.append("</tbody></table>")
    fail_body, n_fail = _failure_page(results, ds, out, max_failures_per_model, scenarios)
    if ds is None:
        fail_body = "<p>no dataset given: map, camera and BEV views are omitted</p>" + fail_body
    index, failures = out / "index.html", out / "failures.html"
    write_bytes_atomic(failures, _page(f"{title}: failure browser", "<p><a href='index.html'>back</a></p>"
                                       + fail_body).encode())
    write_bytes_atomic(index, _page(title, "\n".join(body)).encode())
    return ReportPaths(index, failures, tuple(images))
