"""``mdnex synth`` cost: seconds and bytes per scene for each product, and where the time goes.

Runs ``synthesize`` on a few scenes per product (default 2; ``python -m bench synth N``) into a
temporary folder, single-threaded OpenCV, and reports per scene: CPU seconds (process time, the
one-core cost) and wall seconds, bytes on disk per product, plus per-frame render and JPEG-encode
times and the traffic-simulation time. The default set (24 scenes per product) is extrapolated
linearly (cost is linear in ``--scenes``).

Code A/B (``code_ab``): the same scenes again with the renderer's and the simulation's replaced
hot paths swapped back to their earlier implementations (kept below as the anchor: the per-layer
ground fill, the per-quad near clipping and per-face box loop of ``Renderer.render``, and the
simulation's rule checks and path hits), caches cleared before each pass so both start cold; the output trees
must be byte-identical (``identical_output``). ``parts`` times render and simulation both ways on
the same frames and scene.

The Waymo product (TFRecord framing, masked CRC32C per record) then runs twice more in the same
process, caches warm: with the numpy fallback forced (``waymo_numpy_crc``) and with the compiled
CRC32C (``waymo_native_crc_rerun``); all output trees must be byte-identical
(``crc_backends_identical_output``). ``crc_cost`` isolates the framing CRCs: both backends over
the records written. ``--crc native`` or ``--crc numpy`` runs the first pass only, with that backend;
``--no-ab`` skips the code A/B.

Anchor: OpenCV decode of the real nuScenes CAM_FRONT JPEG (1600x900), 6.4 ms steady state in
``perf-anchors.md``, measured (CPU time) in the same run so figures from different machines can be compared.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import statistics
import struct
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from mdnex.synth import camera as _camera
from mdnex.synth import traffic as _traffic
from mdnex.synth.camera import (
    COLORS,
    FAR_M,
    LAYER_FAR_M,
    NEAR_M,
    SHADE,
    UV_LIMIT,
    _agent_parts,
    _clip_near,
    box_faces,
)
from mdnex.synth.traffic import LOOKAHEAD_M, YELLOW_STOP_DECEL, _must_yield

REALDATA = Path(os.environ.get("MDNEX_REALDATA", Path(__file__).resolve().parents[2] / "shared" / "realdata"))
DECODE_ANCHOR_MS = 6.4
DEFAULT_SCENES = 24


# --- the earlier implementations of the replaced hot paths (the code A/B anchor), verbatim ----------------------

def _legacy_polys(self, quads_cam: np.ndarray):
    """Pixel polygons (int32, 2 fractional bits) of camera-frame quads (K, 4, 3), near-clipped."""
    z = quads_cam[..., 2]
    front = z >= NEAR_M
    full = front.all(1)
    part = front.any(1) & ~full
    out = []
    if full.any():
        uv = self._project(quads_cam[full])
        ok = (np.abs(uv) < UV_LIMIT).all((1, 2))
        out.extend(list(np.round(uv[ok] * 4).astype(np.int32)))
    for q in quads_cam[part]:
        cq = _clip_near(q, NEAR_M)
        if len(cq) >= 3:
            uv = self._project(cq)
            if (np.abs(uv) < UV_LIMIT).all():
                out.append(np.round(uv * 4).astype(np.int32))
    return out


def _legacy_render(self, ego: tuple, agents: np.ndarray, agent_kinds: list, signals: dict,
           agent_colors: np.ndarray | None = None, out: np.ndarray | None = None) -> np.ndarray:
    """BGR image (H, W, 3) uint8.

    ego: (x, y, yaw) of the rear axle in the map frame; agents: (N, 7) boxes
    (cx, cy, z0, yaw, length, width, height); signals: {(junction, approach): colour code};
    agent_colors: optional (N, 3) BGR body colours; out: buffer to draw into (overwritten).
    """
    W, H = self.cam.width, self.cam.height
    img = np.empty((H, W, 3), np.uint8) if out is None else out
    # a level camera over flat ground sees the ground plane below the principal row
    horizon = int(np.ceil(self.cam.K[1, 2]))
    cv2.rectangle(img, (0, 0), (W - 1, horizon - 1), self.sky, -1)
    cv2.rectangle(img, (0, horizon), (W - 1, H - 1), self.colors["ground"], -1)
    x, y, yaw = ego
    exy = np.array([x, y])
    fwd = np.array([np.cos(yaw), np.sin(yaw)])
    for (key, quads), cent in zip(self.scene.layers, self._cent):
        rel = cent - exy
        far = LAYER_FAR_M.get(key, FAR_M)
        keep = (rel @ fwd > -8.0) & (np.einsum("ij,ij->i", rel, rel) < far * far)
        if not keep.any():
            continue
        polys = self._polys(self._to_cam(quads[keep], ego))
        if polys:
            color = self.colors[key]
            if key == "road" and self.wet:
                color = tuple(int(c * 0.8) for c in color)
            cv2.fillPoly(img, polys, color, cv2.LINE_8, 2)
    # boxes: static (buildings, signals) and agents together, far to near
    faces, cols, lights = [self._sfaces], [self._scol], [self._slight]
    if len(agents):
        rel = agents[:, :2] - exy
        keep = (rel @ fwd > -10.0) & (np.einsum("ij,ij->i", rel, rel) < FAR_M ** 2)
        kinds = np.array(agent_kinds, dtype=object)[keep]
        base = np.array([COLORS.get(k, (128, 128, 128)) for k in kinds], float).reshape(-1, 3)
        if agent_colors is not None:
            veh = np.isin(kinds, ("car", "truck", "bus"))
            base[veh] = np.asarray(agent_colors, float)[keep][veh]
        pb, pc = _agent_parts(agents[keep], kinds, base)
        if len(pb):
            faces.append(box_faces(pb))
            cols.append(pc * self.light)
            lights.append(-np.ones(len(pb), int))
    F = np.concatenate(faces)
    C = np.concatenate(cols)
    LI = np.concatenate(lights)
    if not len(F):
        return img
    rel = F[:, 0, 0, :2] - exy
    near = (rel @ fwd > -15.0) & (np.einsum("ij,ij->i", rel, rel) < FAR_M ** 2)
    F, C, LI = F[near], C[near], LI[near]
    fc = self._to_cam(F, ego)
    fcent = fc.mean(2)
    centre = fcent.mean(1)
    visible = np.einsum("bfk,bfk->bf", fcent - centre[:, None], fcent) < 0
    front = (fc[..., 2] >= NEAR_M)
    visible &= front.any(-1)
    full = front.all(-1)
    uvf = self._project(fc)
    # cull boxes entirely outside the image (only meaningful when all vertices are in front)
    allfront = full.all(-1)
    umin, umax = uvf[..., 0].min((1, 2)), uvf[..., 0].max((1, 2))
    vmin, vmax = uvf[..., 1].min((1, 2)), uvf[..., 1].max((1, 2))
    onscreen = ~allfront | ((umax > 0) & (umin < W) & (vmax > 0) & (vmin < H))
    visible &= onscreen[:, None]
    uv = np.round(uvf * 4)
    ok = (np.abs(uv) < UV_LIMIT * 4).all((-1, -2))
    uv = uv.astype(np.int64).astype(np.int32)
    shaded = np.minimum(C[:, None, :] * SHADE[None, :, None], 255).astype(int).tolist()
    order = np.argsort(-np.einsum("bk,bk->b", centre, centre))
    order = order[visible[order].any(1)]
    for b in order.tolist():
        vis = visible[b]
        for f in range(5):
            if not vis[f]:
                continue
            col = shaded[b][f]
            if full[b, f]:
                if ok[b, f]:
                    cv2.fillPoly(img, [uv[b, f]], col, cv2.LINE_8, 2)
            else:
                polys = self._polys(fc[b, f][None])
                if polys:
                    cv2.fillPoly(img, polys, col, cv2.LINE_8, 2)
        if LI[b] >= 0 and vis[1] and centre[b] @ centre[b] < 90.0 ** 2:
            self._draw_lamps(img, F[b], signals.get(self._light_keys[LI[b]], -1), ego)
    return img


def _legacy_rule_stops(self, i: int, step: int, t: float, nxt: dict, busy: set, occupied: set) -> list:
    """(acceleration, reason, reference) of each rule that holds vehicle i this step: a stop
    line, occupied crosswalks and, for the ego, a lane change it waits for."""
    out = []
    stop = self._stop_line(i, step, t, nxt, busy)
    if stop is not None:
        out.append(stop)
    cws = self.paths[i].crosswalks
    if i == 0 and self.staging is not None and self.staging.midblock is not None:
        cws = cws + (self.staging.midblock,)
    for c0, _, cw in cws:
        g = c0 - 1.0 - (self.s[i] + self.front[i])
        if g <= LOOKAHEAD_M and cw in occupied and g > -0.8:
            out.append((self._halt(i, g), "crosswalk", cw))
    if i == 0:
        wait = self._lane_change_wait()
        if wait is not None:
            out.append(wait)
    return out


def _legacy_stop_line(self, i: int, step: int, t: float, nxt: dict, busy: set) -> tuple | None:
    """The first stop line ahead within the look-ahead: red / yellow (unless too close to stop
    comfortably), a left turn yielding on a shared green, or an all-way stop."""
    for s_stop, jid, app in self.paths[i].stops:
        g = s_stop - (self.s[i] + self.front[i])
        if g < -0.5:
            continue
        if g > LOOKAHEAD_M:
            return None
        if self.town.junctions[jid].control == "stop":
            return self._all_way_stop(i, s_stop, jid, g, t, busy)
        col = int(self.sig_hist[step, jid, app])
        if col == 0 or (col == 1 and g > self.v[i] ** 2 / (2 * YELLOW_STOP_DECEL)):
            return self._halt(i, g), "red" if col == 0 else "yellow", jid
        if _must_yield(self.town, i, jid, app, nxt, self.v):
            return self._halt(i, g), "yield", jid
        return None
    return None


def _legacy_path_hits(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Agents on each vehicle's path ahead (vectorised over vehicles x points x agents): per
    (vehicle, agent) whether it is hit, the gap to it [m] and the path heading there [rad]."""
    det, n_veh = self.det, 1 + self.n_mov
    ax_, ay_, ah_ = self.bank.gather(self.s[:, None] + self.look[None, :])
    # an agent is its centre and the two ends of its length axis (float32: this is the hot path)
    cxy = np.cos(self.pyaw[det]) * self.ext, np.sin(self.pyaw[det]) * self.ext
    qx = np.concatenate([self.px[det], self.px[det] - cxy[0], self.px[det] + cxy[0]]).astype(np.float32)
    qy = np.concatenate([self.py[det], self.py[det] - cxy[1], self.py[det] + cxy[1]]).astype(np.float32)
    ax32, ay32 = ax_.astype(np.float32), ay_.astype(np.float32)
    d2 = (ax32[:, :, None] - qx[None, None, :]) ** 2 + (ay32[:, :, None] - qy[None, None, :]) ** 2
    hit = (d2 < self.thr2[:, None, :]).reshape(len(self.s), len(self.look), 3, len(det)).any(2)
    hit[np.arange(n_veh), :, np.arange(n_veh)] = False
    alive = np.concatenate([self.active, np.ones(len(self.crossers), bool)])
    hit &= alive[None, None, :]
    hit[~self.active] = False
    kfirst = np.argmax(hit, axis=1)
    gap = self.look[kfirst] - self.front[:, None]
    return hit.any(1), gap, np.take_along_axis(ah_, kfirst, axis=1)


_LEGACY = ((_camera.Renderer, "render", _legacy_render), (_camera.Renderer, "_polys", _legacy_polys),
           (_traffic._Simulation, "_rule_stops", _legacy_rule_stops),
           (_traffic._Simulation, "_stop_line", _legacy_stop_line),
           (_traffic._Simulation, "_path_hits", _legacy_path_hits))


@contextlib.contextmanager
def _code(name: str):
    """Run with the current code (``current``) or with the replaced hot paths swapped back (``legacy``)."""
    saved = [(cls, attr, getattr(cls, attr)) for cls, attr, _ in _LEGACY]
    if name == "legacy":
        for cls, attr, fn in _LEGACY:
            setattr(cls, attr, fn)
    try:
        yield
    finally:
        for cls, attr, fn in saved:
            setattr(cls, attr, fn)


def _clear_caches() -> None:
    """Towns, static render scenes, renderers and stacked tracks are cached per process: start cold."""
    from mdnex.synth import nuscenes_writer, scene, snapshot

    scene._TOWNS.clear()
    nuscenes_writer._RENDERERS.clear()
    snapshot._ARRAYS.clear()


def _median_ms(fn, repeat: int, clock=time.perf_counter) -> float:
    out = []
    for _ in range(repeat):
        t = clock()
        fn()
        out.append(clock() - t)
    return statistics.median(out) * 1e3


def _dir_bytes(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def _tree_digest(root: Path) -> str:
    """sha256 over the relative paths and bytes of all files under ``root``."""
    h = hashlib.sha256()
    for f in sorted(p for p in root.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


@contextlib.contextmanager
def _crc_backend(name: str):
    """Run with the compiled CRC32C (``native``, as installed) or the numpy fallback forced (``numpy``)."""
    from mdnex.io import tfrecord as tr

    saved = tr._NATIVE
    if name == "numpy":
        tr._NATIVE = None
    try:
        yield
    finally:
        tr._NATIVE = saved


def _parts() -> dict:
    from mdnex.synth.camera import Renderer, static_scene
    from mdnex.synth.nuscenes_writer import camera
    from mdnex.synth.scene import generate, scene_specs, town_for
    from mdnex.synth.snapshot import render_frame
    from mdnex.synth.waymo_writer import front_camera

    spec = scene_specs("nuscenes", 1, 0, 20.0, 1_533_100_000_000_000)[0]
    town = town_for(spec.location, 0)
    out: dict = {}
    sims = {}
    for code in ("legacy", "current"):
        with _code(code):
            t = time.process_time()
            sims[code] = generate(spec, town, 2.588, tries=1)
            out["simulate_20s_scene_cpu_s" + ("_legacy" if code == "legacy" else "")] = \
                round(time.process_time() - t, 3)
    g = sims["current"]
    same_sim = all(np.array_equal(a.x, b.x) and np.array_equal(a.y, b.y) and np.array_equal(a.yaw, b.yaw)
                   for a, b in zip(sims["legacy"].sim.tracks, g.sim.tracks))
    out["simulation_identical"] = bool(same_sim and np.array_equal(sims["legacy"].sim.ego.hi["x"], g.sim.ego.hi["x"]))
    static = static_scene(town, 0)
    for name, cam in (("nuscenes_1600x900", camera()), ("waymo_1920x1280", front_camera())):
        r = Renderer(static, cam)
        ts = np.linspace(0, 19.0, 12)
        cost = {"legacy": 0.0, "current": 0.0}
        same = True
        for _ in range(2):
            for x in ts:
                frames = {}
                for code in ("legacy", "current"):
                    with _code(code):
                        t = time.process_time()
                        frames[code] = render_frame(r, g.sim, float(x)).copy()
                        cost[code] += time.process_time() - t
                same &= bool(np.array_equal(frames["legacy"], frames["current"]))
        n = 2 * len(ts)
        img = render_frame(r, g.sim, 10.0).copy()
        enc = _median_ms(lambda: cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80]), 7, time.process_time)
        size = len(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])[1])
        out[name] = {"render_ms": round(cost["current"] / n * 1e3, 2),
                     "render_ms_legacy": round(cost["legacy"] / n * 1e3, 2),
                     "render_speedup": round(cost["legacy"] / max(cost["current"], 1e-9), 2),
                     "frames_identical": same, "jpeg_encode_ms": round(enc, 2), "jpeg_bytes": size}
    return out


def _crc_cost(root: Path, n: int) -> dict:
    """CPU seconds per scene that framing the Waymo product's records costs (the writer's two
    masked CRC32C per record: 8 length bytes and the payload), per backend, on the files written."""
    from mdnex.io import tfrecord as tr

    payloads = [p for f in sorted(root.rglob("*.tfrecord*")) for p in tr.read_records(f, verify=False)]
    heads = [struct.pack("<Q", len(p)) for p in payloads]
    out = {"records_per_scene": round(len(payloads) / n, 1),
           "record_mb_per_scene": round(sum(map(len, payloads)) / n / 1e6, 2)}
    for name in ("native", "numpy"):
        if name == "native" and tr._NATIVE is None:
            continue
        with _crc_backend(name):
            t = time.process_time()
            for h, p in zip(heads, payloads):
                tr.masked_crc32c(h)
                tr.masked_crc32c(p)
            out[f"{name}_crc_cpu_s_per_scene"] = round((time.process_time() - t) / n, 3)
    if "native_crc_cpu_s_per_scene" in out:
        native = max(out["native_crc_cpu_s_per_scene"], 1e-6)
        out["numpy_vs_native"] = round(out["numpy_crc_cpu_s_per_scene"] / native, 1)
        out["default_set_crc_cpu_s_numpy"] = round(out["numpy_crc_cpu_s_per_scene"] * DEFAULT_SCENES, 1)
        out["default_set_crc_cpu_s_native"] = round(out["native_crc_cpu_s_per_scene"] * DEFAULT_SCENES, 2)
    return out


def _product(tmp: Path, fmt: str, n: int, crc: str, tag: str = "", code: str = "current",
             cold: bool = False) -> tuple[dict, str]:
    from mdnex.synth.run import SynthConfig, synthesize

    out = Path(tmp) / f"{fmt}-{crc}{tag}-{code}"
    if cold:
        _clear_caches()
    with _crc_backend(crc), _code(code):
        t, c = time.perf_counter(), time.process_time()
        summary = synthesize(out, SynthConfig(scenes=n, seed=0, formats=(fmt,)))
        wall, cpu = time.perf_counter() - t, time.process_time() - c
    disk = _dir_bytes(out / fmt)
    entry = {"code": code, "crc_backend": crc, "cpu_s": round(cpu, 3), "cpu_s_per_scene": round(cpu / n, 2),
             "wall_s_per_scene": round(wall / n, 2),
             "bytes_per_scene": int(disk / n), "bytes_by_part": summary[fmt]["bytes"],
             "default_set_cpu_s_estimate": round(cpu / n * DEFAULT_SCENES, 1)}
    if fmt == "waymo":
        scen = sum(f.stat().st_size for f in (out / "waymo" / "scenario").iterdir())
        perc = sum(f.stat().st_size for f in (out / "waymo" / "perception").iterdir())
        entry["bytes_per_perception_segment"] = int(perc / n)
        entry["bytes_per_womd_scenario"] = int(scen / n)
    if fmt == "waymo":
        entry["crc_cost"] = _crc_cost(out / fmt, n)
    return entry, _tree_digest(out / fmt)


def main(argv=()) -> dict:
    from mdnex.io import tfrecord as tr

    argv = list(argv)
    crc = "both"
    if "--crc" in argv:
        k = argv.index("--crc")
        crc = argv[k + 1] if k + 1 < len(argv) else ""
        del argv[k:k + 2]
        if crc not in ("native", "numpy", "both"):
            raise SystemExit("bench synth: --crc takes native, numpy or both")
    if crc == "both" and tr.CRC_BACKEND != "native":
        crc = "numpy"  # no compiled CRC32C installed: only the fallback can run
    code_ab = "--no-ab" not in argv
    argv = [a for a in argv if a != "--no-ab"]
    n = int(argv[0]) if argv else 2
    cv2.setNumThreads(1)
    anchor = REALDATA / "nuscenes" / "samples" / "CAM_FRONT" / \
        "n015-2018-07-24-11-22-45+0800__CAM_FRONT__1532402927612460.jpg"
    res: dict = {"scenes_per_product": n, "crc_backend_installed": tr.CRC_BACKEND}
    if anchor.is_file():
        buf = np.frombuffer(anchor.read_bytes(), np.uint8)
        dec = _median_ms(lambda: cv2.imdecode(buf, cv2.IMREAD_COLOR), 15, time.process_time)
        res["anchor"] = {"name": "real CAM_FRONT JPEG decode 1600x900", "reference_ms": DECODE_ANCHOR_MS,
                         "measured_ms": round(dec, 2), "machine_vs_reference": round(dec / DECODE_ANCHOR_MS, 2)}
    res["parts"] = _parts()
    if "anchor" in res:
        dec = res["anchor"]["measured_ms"]
        for k in ("nuscenes_1600x900", "waymo_1920x1280"):
            res["parts"][k]["render_vs_anchor_decode"] = round(res["parts"][k]["render_ms"] / dec, 2)
    main_crc = "native" if crc == "both" else crc
    with tempfile.TemporaryDirectory() as tmp:
        per, digests, old = {}, {}, {}
        for fmt in ("nuscenes", "waymo"):
            per[fmt], digests[fmt] = _product(Path(tmp), fmt, n, main_crc, cold=True)
            if code_ab:
                # the same scenes with the replaced hot paths swapped back, caches cold as above
                old[fmt] = _product(Path(tmp), fmt, n, main_crc, code="legacy", cold=True)
        digest = digests["waymo"]
        res["products"] = per
        res["default_set_cpu_s_estimate"] = round(sum(v["default_set_cpu_s_estimate"] for v in per.values()), 1)
        res["budget_s"] = 30
        if code_ab:
            legacy_cpu = sum(v[0]["cpu_s"] for v in old.values()) / n
            current_cpu = sum(v["cpu_s"] for v in per.values()) / n
            res["code_ab"] = {
                "scenes_per_product": n,
                "cpu_s_per_scene_legacy": {fmt: v[0]["cpu_s_per_scene"] for fmt, v in old.items()},
                "cpu_s_per_scene_current": {fmt: v["cpu_s_per_scene"] for fmt, v in per.items()},
                "default_set_cpu_s_legacy": round(legacy_cpu * DEFAULT_SCENES, 1),
                "default_set_cpu_s_current": round(current_cpu * DEFAULT_SCENES, 1),
                "speedup": round(legacy_cpu / max(current_cpu, 1e-9), 2),
                "identical_output": all(old[fmt][1] == digests[fmt] for fmt in old)}
        if crc == "both":
            # A/B on equal footing: both after the runs above (caches warm), fallback first
            alt, alt_digest = _product(Path(tmp), "waymo", n, "numpy")
            ab, ab_digest = _product(Path(tmp), "waymo", n, "native", tag="ab")
            res["waymo_numpy_crc"] = alt
            res["waymo_native_crc_rerun"] = ab
            res["crc_backends_identical_output"] = alt_digest == digest == ab_digest
            saved = alt["cpu_s_per_scene"] - ab["cpu_s_per_scene"]
            res["crc_native_vs_numpy"] = {
                "waymo_cpu_s_per_scene_numpy": alt["cpu_s_per_scene"],
                "waymo_cpu_s_per_scene_native": ab["cpu_s_per_scene"],
                "waymo_speedup": round(alt["cpu_s_per_scene"] / ab["cpu_s_per_scene"], 2),
                "default_set_cpu_s_saved_estimate": round(saved * DEFAULT_SCENES, 1),
                "crc_only_default_set_cpu_s_numpy": ab["crc_cost"].get("default_set_crc_cpu_s_numpy"),
                "crc_only_default_set_cpu_s_native": ab["crc_cost"].get("default_set_crc_cpu_s_native"),
                "crc_only_numpy_vs_native": ab["crc_cost"].get("numpy_vs_native")}
    return res
