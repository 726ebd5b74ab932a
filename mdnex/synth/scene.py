"""Scene specifications and the simulate-and-explain step shared by both writers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mdnex import constants as C
from mdnex.synth import scenarios
from mdnex.synth.explain import Explanation, explain, scene_tags
from mdnex.synth.traffic import SceneSim, SimConfig, simulate
from mdnex.synth.world import LOCATIONS, Town, build_town

WEATHERS = ("sunny", "cloudy", "rain")
TIMES_OF_DAY = ("day", "dusk", "night")


@dataclass(frozen=True)
class SceneSpec:
    """One scene to generate: where, how long [s], when (t0_us, Unix microseconds), conditions."""

    index: int
    name: str
    location: str
    seed: int
    duration_s: float
    t0_us: int
    weather: str
    time_of_day: str
    scenario: str = C.SCENARIO_NOMINAL   # the interaction staged in it (mdnex.synth.scenarios)

    def __post_init__(self) -> None:
        if self.location not in LOCATIONS:
            raise ValueError(f"unknown location {self.location!r}")
        if self.weather not in WEATHERS or self.time_of_day not in TIMES_OF_DAY:
            raise ValueError("unknown weather or time of day")
        if not self.duration_s > 0 or self.t0_us <= 0:
            raise ValueError("scene needs a positive duration and start time")
        if self.scenario not in scenarios.SCENARIO_MIX:
            raise ValueError(f"unknown scenario {self.scenario!r}")


@dataclass(frozen=True)
class GeneratedScene:
    spec: SceneSpec
    sim: SceneSim
    explanations: tuple
    tags: tuple


def scene_specs(kind: str, n: int, seed: int, duration_s: float, t_base_us: int) -> list[SceneSpec]:
    """``n`` scene specs of one product ("nuscenes", "waymo_segment", "womd"), deterministic in seed."""
    rng = np.random.default_rng([seed, {"nuscenes": 1, "waymo_segment": 2, "womd": 3}[kind]])
    mix = scenarios.assign(n, np.random.default_rng([seed, {"nuscenes": 1, "waymo_segment": 2, "womd": 3}[kind], 5]))
    out = []
    for i in range(n):
        w = WEATHERS[int(rng.choice(3, p=[0.6, 0.25, 0.15]))]
        tod = TIMES_OF_DAY[int(rng.choice(3, p=[0.65, 0.15, 0.2]))]
        loc = LOCATIONS[i % len(LOCATIONS)]
        out.append(SceneSpec(index=i, name=f"{kind}-{i:04d}", location=loc, seed=int(rng.integers(2 ** 31)),
                             duration_s=duration_s, t0_us=int(t_base_us + i * 1_800_000_000 + rng.integers(1e6)),
                             weather=w, time_of_day=tod, scenario=mix[i]))
    return out


_TOWNS: dict = {}


def town_for(location: str, seed: int) -> Town:
    key = (location, seed)
    if key not in _TOWNS:
        _TOWNS[key] = build_town(location, seed)
    return _TOWNS[key]


def generate(spec: SceneSpec, town: Town, wheelbase_m: float, ego_size=None, config: SimConfig | None = None,
             tries: int = 2) -> GeneratedScene:
    """Simulate a scene and explain it. A nearly static nominal scene is re-drawn once; an
    interactive one is re-drawn (up to 4 times) until its staged interaction reaches the ego,
    else it stays nominal (``sim.scenario`` says which it is)."""
    # the ego should move at 1.5 m/s on average: 30 m in a 20 s scene
    cfg = config or SimConfig(duration_s=spec.duration_s, min_travel_m=1.5 * spec.duration_s,
                              slack_s=min(8.0, 0.4 * spec.duration_s))
    best = None
    staged = spec.scenario != C.SCENARIO_NOMINAL
    for k in range(4 if staged else tries):
        sim = simulate(town, cfg, spec.seed * 7 + k, wheelbase_m, ego_size=ego_size, scenario=spec.scenario)
        travel = float(sim.ego.s[-1] - sim.ego.s[0])
        score = (sim.scenario == spec.scenario, travel)
        if best is None or score > best[0]:
            best = (score, sim)
        # the simulator already picked the best window; only a nearly static ego is re-drawn
        if (sim.scenario == spec.scenario or not staged) and travel >= 0.25 * cfg.min_travel_m:
            break
    sim = best[1]
    ex = explain(town, sim.ego)
    tags = scene_tags(town, sim.ego, ex)
    return GeneratedScene(spec=spec, sim=sim, explanations=tuple(ex), tags=tuple(tags))


def description(g: GeneratedScene) -> str:
    """A nuScenes-style scene description: conditions first, then manoeuvre tags."""
    parts = []
    if g.spec.time_of_day != "day":
        parts.append(g.spec.time_of_day.capitalize())
    if g.spec.weather == "rain":
        parts.append("Rain" if not parts else "rain")
    elif g.spec.weather == "cloudy":
        parts.append("Cloudy" if not parts else "cloudy")
    parts.extend(g.tags)
    text = ", ".join(parts)
    return text[:1].upper() + text[1:]


def explanation_records(g: GeneratedScene, source_id: str, t0_us: int) -> list[dict]:
    """JSON-lines records of a scene's explanations (times absolute, microseconds)."""
    return [{"source_id": source_id, "start_us": int(t0_us + round(e.start_s * 1e6)),
             "end_us": int(t0_us + round(e.end_s * 1e6)), "maneuver": e.maneuver, "action": e.action,
             "justification": e.justification} for e in g.explanations]


def scenario_records(g: GeneratedScene, source_id: str, t0_us: int) -> list[dict]:
    """JSON-lines scenario tags of a scene (like nuPlan's ``scenario_tag`` table, with time spans):
    one record per stretch of the staged interaction (gaps under 1 s merged), or one ``nominal``
    record over the whole scene. Times absolute, microseconds."""
    sim = g.sim
    dt_us = int(round(1e6 * float(sim.ego.t_s[1] - sim.ego.t_s[0]))) if len(sim.ego.t_s) > 1 else 100_000
    end_us = int(t0_us + (len(sim.ego.t_s) - 1) * dt_us)
    if sim.scenario == C.SCENARIO_NOMINAL or sim.interaction is None or not sim.interaction.any():
        return [{"source_id": source_id, "start_us": int(t0_us), "end_us": end_us, "type": C.SCENARIO_NOMINAL}]
    on = np.nonzero(sim.interaction)[0]
    spans = [[on[0], on[0]]]
    for k in on[1:]:
        if k - spans[-1][1] <= 10:
            spans[-1][1] = k
        else:
            spans.append([k, k])
    return [{"source_id": source_id, "start_us": int(t0_us + a * dt_us), "end_us": int(t0_us + b * dt_us),
             "type": sim.scenario} for a, b in spans]


__all__ = ["SceneSpec", "GeneratedScene", "scene_specs", "town_for", "generate", "description",
           "explanation_records", "scenario_records", "Explanation"]
