"""Stored episode -> the metric core's :class:`~mdnex.metrics.scene.Scene` (read once per episode)."""

from __future__ import annotations

from mdnex.errors import MdnexError
from mdnex.metrics.config import MetricConfig
from mdnex.metrics.scene import Scene, scene_from_tables

FRAME_COLUMNS = ["frame_index", "x_m", "y_m", "yaw_rad", "speed_mps", "steer_rad", "speed_norm", "has_image"]


def scene_from_episode(ep, cfg: MetricConfig) -> Scene:
    """Read the tables the rules need from a ``mdnex.io.reader.Episode``; bad content -> MdnexError."""
    where = f"episode {ep.episode_id}"
    try:
        frames = ep.frames(FRAME_COLUMNS)
        agents = ep.agents(["frame_index", "track_id", "agent_class", "x_m", "y_m", "yaw_rad", "length_m",
                            "width_m", "vx_mps", "vy_mps", "valid"])
        map_df = ep.map_geometries()
        signals = ep.signals()
    except MdnexError:
        raise
    except Exception as e:  # malformed geometry or tables
        raise MdnexError(where, f"unreadable episode tables ({type(e).__name__}: {e})") from None
    if len(frames) < 2:
        raise MdnexError(where, f"needs at least 2 frames, has {len(frames)}")
    if not frames["frame_index"].is_monotonic_increasing or frames["frame_index"].iloc[0] != 0:
        raise MdnexError(where, "frames.frame_index must run 0, 1, 2, ...")
    bad = frames[["x_m", "y_m", "yaw_rad", "speed_mps"]].isna().any(axis=1)
    if bad.any():
        raise MdnexError(where, f"logged ego pose is missing at frame {int(frames['frame_index'][bad].iloc[0])}")
    try:
        return scene_from_tables(ep.meta, frames, agents, map_df, signals, cfg)
    except (ValueError, KeyError) as e:
        raise MdnexError(where, str(e)) from None
