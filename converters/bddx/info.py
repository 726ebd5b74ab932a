"""BDD100K "info" files: the GPS/IMU record of a video, and the ego track derived from it.

Layout (one JSON object per video, ``info/<videoid>.json``, as in BDD100K's ``bdd100k_info``):

* ``startTime``, ``endTime``: Unix time of the recording's first and last moment [ms];
* ``rideID``, ``id``, ``filename``, ``timelapse``: identity (the converter matches files by name);
* ``locations``: the phone's fused location, about 1 Hz: ``timestamp`` [ms], ``latitude``,
  ``longitude`` [deg, WGS84], ``speed`` [m/s], ``course`` [deg clockwise from north], ``accuracy`` [m];
* ``gps``: raw GPS fixes: ``timestamp``, ``latitude``, ``longitude``, ``altitude`` [m],
  ``speed``, ``horizontal accuracy``, ``vertical accuracy`` [m];
* ``accelerometer``, ``gyro``: ``timestamp`` [ms], ``x``, ``y``, ``z`` [m/s^2, rad/s] in the phone frame.

Projection: fixes are mapped to a local east-north-up tangent plane about the first valid fix
(WGS84 geodetic -> ECEF -> ENU, exact, no small-angle approximation); altitude is not used (z = 0,
phone altitude is too noisy for a ground track). Between fixes the position is a cubic Hermite
curve through the fixes whose tangents are the reported velocities (speed along course), so the
10 Hz track has the logged speed at each fix; yaw is the course (ENU yaw = pi/2 - course) interpolated
along the shortest arc. ``locations`` is used when present, else ``gps`` (course then from the
track's direction of travel).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mdnex.errors import MdnexError
from mdnex.geometry.se2 import wrap_angle

WGS84_A_M = 6_378_137.0
WGS84_F = 1.0 / 298.257223563
MIN_FIXES = 2


@dataclass(frozen=True)
class InfoFile:
    """The parts of an info file the converter uses; times in Unix microseconds."""

    path: Path
    start_us: int
    end_us: int
    fix_t_us: np.ndarray         # (N,) int64
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    speed_mps: np.ndarray        # NaN where not reported
    course_deg: np.ndarray       # NaN where not reported
    gyro_t_us: np.ndarray
    gyro_radps: np.ndarray       # (M, 3)
    accel_t_us: np.ndarray
    accel_mps2: np.ndarray       # (K, 3)
    fix_source: str              # "locations" or "gps"


def _num(v) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return float("nan")
    return x if np.isfinite(x) else float("nan")


def _xyz(rows, path: Path, key: str) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(rows, list):
        return np.zeros(0, np.int64), np.zeros((0, 3))
    t, v = [], []
    for r in rows:
        if isinstance(r, dict) and "timestamp" in r:
            t.append(_num(r["timestamp"]))
            v.append([_num(r.get(a)) for a in "xyz"])
    t, v = np.asarray(t, float), np.asarray(v, float).reshape(-1, 3)
    ok = np.isfinite(t)
    return np.round(t[ok] * 1000).astype(np.int64), v[ok]


def read_info(path: str | Path) -> InfoFile:
    """Read one info JSON; a file without two usable fixes is an error naming it."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise MdnexError(path, f"cannot read the info file ({e.strerror})") from None
    except ValueError as e:
        raise MdnexError(path, f"not JSON ({e})") from None
    if not isinstance(data, dict):
        raise MdnexError(path, "not a BDD100K info object")
    source = "locations" if isinstance(data.get("locations"), list) and data["locations"] else "gps"
    rows = [r for r in (data.get(source) or []) if isinstance(r, dict)]
    t = np.array([_num(r.get("timestamp")) for r in rows])
    lat = np.array([_num(r.get("latitude")) for r in rows])
    lon = np.array([_num(r.get("longitude")) for r in rows])
    speed = np.array([_num(r.get("speed")) for r in rows])
    course = np.array([_num(r.get("course")) for r in rows])
    ok = np.isfinite(t) & np.isfinite(lat) & np.isfinite(lon) & (np.abs(lat) <= 90) & (np.abs(lon) <= 180)
    speed[speed < 0] = np.nan       # iOS reports -1 for "unknown"
    course[course < 0] = np.nan
    t, lat, lon, speed, course = t[ok], lat[ok], lon[ok], speed[ok], course[ok]
    order = np.argsort(t, kind="stable")
    t, lat, lon, speed, course = t[order], lat[order], lon[order], speed[order], course[order]
    keep = np.concatenate([[True], np.diff(t) > 0]) if len(t) else np.zeros(0, bool)
    t, lat, lon, speed, course = t[keep], lat[keep], lon[keep], speed[keep], course[keep]
    if len(t) < MIN_FIXES:
        raise MdnexError(path, f"{len(t)} usable {source} fixes (need {MIN_FIXES})")
    gt, gv = _xyz(data.get("gyro"), path, "gyro")
    at, av = _xyz(data.get("accelerometer"), path, "accelerometer")
    start = _num(data.get("startTime"))
    end = _num(data.get("endTime"))
    t_us = np.round(t * 1000).astype(np.int64)
    return InfoFile(path=path, start_us=int(round(start * 1000)) if np.isfinite(start) else int(t_us[0]),
                    end_us=int(round(end * 1000)) if np.isfinite(end) else int(t_us[-1]),
                    fix_t_us=t_us, lat_deg=lat, lon_deg=lon, speed_mps=speed, course_deg=course,
                    gyro_t_us=gt, gyro_radps=gv, accel_t_us=at, accel_mps2=av, fix_source=source)


def geodetic_to_ecef(lat_deg, lon_deg, h_m=0.0) -> np.ndarray:
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    e2 = WGS84_F * (2 - WGS84_F)
    n = WGS84_A_M / np.sqrt(1 - e2 * np.sin(lat) ** 2)
    h = np.broadcast_to(np.asarray(h_m, float), np.shape(lat))
    return np.stack([(n + h) * np.cos(lat) * np.cos(lon), (n + h) * np.cos(lat) * np.sin(lon),
                     (n * (1 - e2) + h) * np.sin(lat)], axis=-1)


def enu_from_geodetic(lat_deg, lon_deg, lat0_deg: float, lon0_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """East, north [m] of WGS84 points in the tangent plane at (lat0, lon0) (height 0)."""
    d = geodetic_to_ecef(lat_deg, lon_deg) - geodetic_to_ecef(lat0_deg, lon0_deg)
    la, lo = np.radians(lat0_deg), np.radians(lon0_deg)
    east = -np.sin(lo) * d[..., 0] + np.cos(lo) * d[..., 1]
    north = (-np.sin(la) * np.cos(lo) * d[..., 0] - np.sin(la) * np.sin(lo) * d[..., 1]
             + np.cos(la) * d[..., 2])
    return east, north


def geodetic_from_enu(east_m, north_m, lat0_deg: float, lon0_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of :func:`enu_from_geodetic` for points on the ellipsoid (two Newton steps)."""
    east_m, north_m = np.asarray(east_m, float), np.asarray(north_m, float)
    e2 = WGS84_F * (2 - WGS84_F)
    la0 = np.radians(lat0_deg)
    m = WGS84_A_M * (1 - e2) / (1 - e2 * np.sin(la0) ** 2) ** 1.5
    n = WGS84_A_M / np.sqrt(1 - e2 * np.sin(la0) ** 2)
    lat = lat0_deg + np.degrees(north_m / m)
    lon = lon0_deg + np.degrees(east_m / (n * np.cos(la0)))
    for _ in range(3):
        e, nn = enu_from_geodetic(lat, lon, lat0_deg, lon0_deg)
        lat = lat + np.degrees((north_m - nn) / m)
        lon = lon + np.degrees((east_m - e) / (n * np.cos(np.radians(lat))))
    return lat, lon


def course_to_yaw(course_deg) -> np.ndarray:
    """ENU yaw [rad, counter-clockwise from east] of a course [deg clockwise from north]."""
    return wrap_angle(np.pi / 2 - np.radians(course_deg))


@dataclass(frozen=True)
class EgoTrack:
    """Ego poses on the requested times in the tangent plane (x east, y north) [m, rad], and which
    times the fixes cover (``inside``); ``origin`` = (lat, lon) of the tangent point [deg]."""

    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray
    inside: np.ndarray
    origin_deg: tuple[float, float]


def ego_track(info: InfoFile, t_us: np.ndarray) -> EgoTrack:
    """Positions and yaw of the ego at times ``t_us`` (see the module notes for the projection)."""
    lat0, lon0 = float(info.lat_deg[0]), float(info.lon_deg[0])
    e, n = enu_from_geodetic(info.lat_deg, info.lon_deg, lat0, lon0)
    tf = (info.fix_t_us - info.fix_t_us[0]) / 1e6
    # direction of travel where no course is reported
    de, dn = np.gradient(e, tf), np.gradient(n, tf)
    moved = np.hypot(de, dn) > 0.2
    yaw_fix = np.where(np.isfinite(info.course_deg), course_to_yaw(np.nan_to_num(info.course_deg)),
                       np.arctan2(dn, de))
    if not moved.any() and not np.isfinite(info.course_deg).any():
        yaw_fix = np.zeros(len(e))
    speed = np.where(np.isfinite(info.speed_mps), info.speed_mps, np.hypot(de, dn))
    ve, vn = speed * np.cos(yaw_fix), speed * np.sin(yaw_fix)
    t = (np.asarray(t_us, np.int64) - info.fix_t_us[0]) / 1e6
    inside = (t >= tf[0] - 1e-9) & (t <= tf[-1] + 1e-9)
    tc = np.clip(t, tf[0], tf[-1])
    k = np.clip(np.searchsorted(tf, tc, side="right") - 1, 0, len(tf) - 2)
    h = tf[k + 1] - tf[k]
    s = (tc - tf[k]) / h
    h00, h10, h01, h11 = 2 * s ** 3 - 3 * s ** 2 + 1, s ** 3 - 2 * s ** 2 + s, -2 * s ** 3 + 3 * s ** 2, s ** 3 - s ** 2
    x = h00 * e[k] + h10 * h * ve[k] + h01 * e[k + 1] + h11 * h * ve[k + 1]
    y = h00 * n[k] + h10 * h * vn[k] + h01 * n[k + 1] + h11 * h * vn[k + 1]
    uy = np.unwrap(yaw_fix)
    yaw = wrap_angle(uy[k] + s * (uy[k + 1] - uy[k]))
    return EgoTrack(x, y, yaw, inside, (lat0, lon0))
