"""``physnav-dg``: PhysNav-DG, re-implemented from the paper's description (both branches).

What is the paper's (arXiv 2505.01881, from its abstract and summaries): a dual-branch
navigator whose *classical branch* fuses several sensors with a *modified adaptive Kalman
filter whose noise parameters adapt to the environmental context*, and whose *semantic
branch* (a vision-language model) supplies scene cues to the planner; a dual output, an
action and a natural-language rationale.

What is filled in here (standard techniques, chosen by mdnex):

* **sensors**: the documented ``sensors`` input (noisy GNSS, IMU yaw rate, wheel speed,
  :mod:`mdnex.sim.sensors`); the model declares neither ``pose`` nor ``goal`` nor ``bev``, so it
  is given no localisation (``summary.json["localisation"] == "estimated"``) and navigates by
  the route it gets at reset, in the map frame, starting from the episode origin;
* **classical branch** (:mod:`mdnex.models.baselines.nav_filter`): an innovation-adaptive EKF
  over CTRV ``[x, y, yaw, v, yaw_rate]`` with a map-matching lateral pseudo-measurement; the
  context scaling of the GNSS noise by scene tags and urban-canyon flags is an inferred mapping;
* **semantic branch** (:mod:`mdnex.models.cues`): a small CNN trained with ``mdnex train --model
  physnav-dg`` stands in for the VLM; it predicts a red / yellow light ahead and its stop-line
  distance, a vehicle and a vulnerable road user in the path and their gaps; the planner stops
  for red, for yellow where comfortable braking can, keeps a gap to the vehicle and yields
  to the road user;
* **planner**: pure pursuit (Coulter 1992) to a look-ahead point on the route from the filter's
  one-step-ahead prediction (a command takes effect one step later); a fixed cruise speed
  (``cruise_mps``, 9 m/s, chosen on the val split among 7 / 9 / 11 m/s) capped by the route's
  curvature ahead, a ramp to rest at the destination and the cues. It does not pace itself by the
  time limit: with a goal taken from the log, route length over time limit is the logged mean
  speed, a statistic of the expert's motion;
* **rationale**: a template filled from the manoeuvre and its cause; the confidence falls with
  the filter's normalised innovation.

Ablation flags: ``filter=False`` replaces the filter by the raw sensors (latest GNSS fix,
integrated gyro, wheel speed); ``semantic=False`` drops the cue model (the planner is blind).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mdnex.geometry.se2 import to_local
from mdnex.models.baselines.nav_filter import CONTEXT_R_SCALE, AdaptiveKF, RawLocaliser, ctrv_predict
from mdnex.models.baselines.tracking import DenseRoute, curvature_speed_limit, lookahead_m, pure_pursuit_steer
from mdnex.plugin import EpisodeInfo, ModelPlugin
from mdnex.sim.observation import SENSOR_FIELDS, Actions, Observations

_WHEEL = SENSOR_FIELDS.index("wheel_speed_mps")
CUE_THRESHOLD = 0.5
"""A cue acts when its (smoothed) probability exceeds this."""
CUE_SMOOTHING = 0.5
"""Weight of the newest probability in the per-episode exponential smoothing of the cues."""
VEHICLE_GAP_M = 5.0
"""Standstill gap kept to a vehicle in the path [m]."""
VRU_GAP_M = 4.0
"""Standstill gap kept to a pedestrian or cyclist in the path [m]."""
STOP_MARGIN_M = 1.0
"""The front bumper stops this far before a stop line [m]."""


@dataclass
class _Episode:
    loc: AdaptiveKF | RawLocaliser
    loc_before: AdaptiveKF | RawLocaliser | None
    last_frame: int
    wheelbase_m: float
    v_max_mps: float
    route: DenseRoute
    start_yaw_rad: float                    # the episode frame puts the first ego pose at (0, 0, 0)
    station_m: float | None = None
    last_frame_before: int = -1
    cues: np.ndarray | None = None          # smoothed (p_red, p_yellow, p_vehicle, p_vru)
    cues_before: np.ndarray | None = None


class PhysNavDGModel(ModelPlugin):
    name = "physnav-dg"
    description = ("PhysNav-DG, re-implemented from the paper's description: adaptive Kalman fusion of noisy "
                   "sensors + a learned camera-cue branch + route tracking + templated rationale.")
    inputs = frozenset({"camera", "sensors"})

    def __init__(self, filter: bool = True, semantic: bool = True, checkpoint: str | None = None,
                 lat_accel_mps2: float = 2.5, window: int = 10, stop_decel_mps2: float = 3.0,
                 cruise_mps: float = 9.0, threads: int | None = 1, **_: Any) -> None:
        super().__init__(filter=bool(filter), semantic=bool(semantic), lat_accel_mps2=float(lat_accel_mps2),
                         window=int(window), stop_decel_mps2=float(stop_decel_mps2),
                         cruise_mps=float(cruise_mps))
        self.cruise_mps = float(cruise_mps)
        self.use_filter, self.use_semantic = bool(filter), bool(semantic)
        self.lat_accel_mps2 = float(lat_accel_mps2)
        self.window = int(window)
        self.stop_decel_mps2 = float(stop_decel_mps2)
        self._eps: dict[str, _Episode] = {}
        self.cue_model, self.cue_sidecar = None, None
        if self.use_semantic:
            import torch  # torch and the cue model load only with the semantic branch on

            from mdnex.models.cues import DEFAULT_CHECKPOINT, load_cue_checkpoint

            if threads:
                torch.set_num_threads(int(threads))
            path = Path(checkpoint) if checkpoint else DEFAULT_CHECKPOINT
            self.cue_model, self.cue_sidecar = load_cue_checkpoint(path)
            self._checkpoint = str(path)

    @classmethod
    def from_checkpoint(cls, path: str | Path, **config: Any) -> PhysNavDGModel:
        return cls(checkpoint=str(path), **config)

    def training_lineage(self) -> dict | None:
        """The cue model's training data (None with the semantic branch off)."""
        return (self.cue_sidecar or {}).get("lineage")

    def reset(self, episodes: Sequence[EpisodeInfo]) -> None:
        for info in episodes:
            tags = {str(info.scene.get(k, "")).lower() for k in ("time_of_day", "weather")}
            scale = float(np.prod([CONTEXT_R_SCALE[t] for t in tags if t in CONTEXT_R_SCALE])) if tags else 1.0
            ro = info.rules.rollout
            loc = (AdaptiveKF(dt_s=float(ro.dt_s), window=self.window, context_scale=scale) if self.use_filter
                   else RawLocaliser(dt_s=float(ro.dt_s)))
            self._eps[info.episode_id] = _Episode(
                loc=loc, loc_before=None, last_frame=-1, wheelbase_m=info.vehicle.wheelbase_m,
                v_max_mps=float(ro.v_max_mps), route=DenseRoute.from_route(info.route), start_yaw_rad=0.0)

    def act(self, observations: Observations) -> Actions:
        n = len(observations)
        steer, speed, conf = np.empty(n), np.empty(n), np.empty(n)
        texts: list[str] = []
        cues = self._cues(observations)
        for i, eid in enumerate(observations.episode_ids):
            ep = self._eps[eid]
            fi = int(observations.frame_index[i])
            if fi == ep.last_frame and ep.loc_before is not None:  # a repeated query: redo, don't advance
                ep.loc, ep.cues = ep.loc_before.copy(), ep.cues_before
                dt = fi - ep.last_frame_before
            else:
                ep.loc_before, ep.cues_before = ep.loc.copy(), ep.cues
                dt = fi - ep.last_frame if ep.last_frame >= 0 else 1
                ep.last_frame_before = ep.last_frame
            ep.last_frame = fi
            steer[i], speed[i], conf[i], text = self._one(ep, observations.sensors[i], None if cues is None else
                                                         {k: v[i] for k, v in cues.items()},
                                                         max(dt, 1) * ep.loc.dt_s)
            texts.append(text)
        return Actions(steer_rad=steer, speed_norm=speed, explanation=tuple(texts), confidence=conf)

    def _cues(self, obs: Observations) -> dict | None:
        """Per query row: the cue model's probabilities and distances (None with the branch off)."""
        if self.cue_model is None or obs.camera_jpeg is None:
            return None
        import torch

        from mdnex.models.cues import Cues, cue_image

        x = np.stack([cue_image(j, self.cue_model.cfg) for j in obs.camera_jpeg])
        with torch.no_grad():
            c = Cues.from_output(self.cue_model(torch.from_numpy(x)))
        seen = np.array([j is not None for j in obs.camera_jpeg])
        return {"p": np.where(seen[:, None], np.stack([c.p_red, c.p_yellow, c.p_vehicle, c.p_vru], 1), 0.0),
                "d": np.stack([c.light_distance_m, c.vehicle_gap_m, c.vru_gap_m], 1)}

    def _one(self, ep: _Episode, sensors, cue: dict | None, dt_s: float) -> tuple[float, float, float, str]:
        """One query: localise (``dt_s`` since the last query [s]), then steer and pick the speed."""
        if ep.loc.s is None:  # the episode origin is the first ego pose: update there, no prediction
            ep.loc.start(0.0, 0.0, ep.start_yaw_rad, float(np.nan_to_num(sensors[_WHEEL])))
            dt_s = 0.0
        s_prior = ep.loc.s
        st_prior = ep.route.project(float(s_prior[0]), float(s_prior[1]), ep.station_m)
        k = int(np.searchsorted(ep.route.station, st_prior))
        k = min(k, len(ep.route.x) - 1)
        s = ep.loc.step(np.asarray(sensors, np.float64), (float(ep.route.x[k]), float(ep.route.y[k]),
                                                          float(ep.route.yaw[k])), dt_s)
        # the command takes effect one step later: act from the predicted pose
        s1, _ = ctrv_predict(s, np.eye(5), np.zeros((5, 5)), ep.loc.dt_s)
        x, y, yaw, v = (float(a) for a in s1[:4])
        ep.station_m = ep.route.project(x, y, ep.station_m)
        tx, ty = ep.route.point_at(ep.station_m + lookahead_m(v))
        steer = pure_pursuit_steer(x, y, yaw, tx, ty, ep.wheelbase_m)
        cruise = min(self.cruise_mps, 0.9 * ep.v_max_mps)
        v_curve = curvature_speed_limit(ep.route, ep.station_m, cruise, self.lat_accel_mps2, stop_at_goal=False)
        v_cmd = curvature_speed_limit(ep.route, ep.station_m, cruise, self.lat_accel_mps2)
        reason = "curve" if v_curve < cruise - 0.5 else "goal" if v_cmd < v_curve - 0.5 else "clear"
        if cue is not None:
            p = cue["p"] if ep.cues is None else CUE_SMOOTHING * cue["p"] + (1 - CUE_SMOOTHING) * ep.cues
            ep.cues = p
            v_cue, cause = self._cue_speed(p, cue["d"], v)
            if v_cue < v_cmd:
                v_cmd, reason = v_cue, cause
        wx, wy = to_local(tx, ty, x, y, yaw)
        text = _explain(steer, v_cmd, v, reason, float(np.hypot(wx, wy)))
        conf = float(np.clip(1.0 / (1.0 + ep.loc.nis), 0.0, 1.0))
        return steer, float(np.clip(v_cmd / ep.v_max_mps, 0.0, 1.0)), conf, text

    def _cue_speed(self, p: np.ndarray, d: np.ndarray, v: float) -> tuple[float, str | None]:
        """The speed cap [m/s] the cues impose and its cause (inf, None when none acts).

        ``p`` (4,) smoothed probabilities of red, yellow, vehicle, VRU; ``d`` (3,) light, vehicle and VRU
        distances from the front bumper [m]."""
        a = self.stop_decel_mps2
        caps: list[tuple[float, str]] = []
        for prob, dist, gap, cause, decel_ok in ((p[0], d[0], STOP_MARGIN_M, "red", 8.0),
                                                  (p[1], d[0], STOP_MARGIN_M, "yellow", a),
                                                  (p[2], d[1], VEHICLE_GAP_M, "vehicle", np.inf),
                                                  (p[3], d[2], VRU_GAP_M, "vru", np.inf)):
            if prob <= CUE_THRESHOLD:
                continue
            room = float(dist) - gap
            if cause in ("red", "yellow") and v * v / (2.0 * decel_ok) > room + 0.5:
                continue  # too late to stop before the line: go on
            caps.append((float(np.sqrt(2.0 * a * max(room, 0.0))), cause))
        return min(caps) if caps else (np.inf, None)


def _explain(steer_rad: float, v_cmd: float, v: float, reason: str, wp_dist_m: float) -> str:
    from mdnex.models.cues import cue_rationale

    if reason in ("red", "yellow", "vehicle", "vru"):
        return cue_rationale(reason, v_cmd < 0.5)
    if reason == "goal":
        return ("The car stops because it has reached its destination." if v_cmd < 0.5
                else "The car slows down because it is close to its destination.")
    turn = "left" if steer_rad > 0.05 else "right" if steer_rad < -0.05 else None
    if turn:
        why = "the road curves ahead" if reason == "curve" else f"the route point is {wp_dist_m:.0f} m ahead"
        return f"The car turns {turn} because {why}."
    if v_cmd > v + 0.5:
        return "The car accelerates because the road ahead is clear."
    if v_cmd < v - 0.5:
        return "The car slows down because the road curves ahead." if reason == "curve" else \
            "The car slows down to its cruise speed."
    return "The car keeps its lane because the route continues straight."
