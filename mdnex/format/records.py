"""Typed records a converter hands to the dataset writer.

A converter fills :class:`EpisodeMeta` (identity, vehicle, origin, calibration, lineage)
and the per-episode tables; the writer derives every statistic of the ``episodes`` row
(route length, speed and curvature stats, extents, modality flags, fingerprint).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from mdnex import constants as C
from mdnex.paths import check_id


@dataclass(frozen=True)
class VehicleSpec:
    """Ego vehicle geometry [m]. The pose reference point is the rear-axle centre."""

    length_m: float = C.DEFAULT_VEHICLE_LENGTH_M
    width_m: float = C.DEFAULT_VEHICLE_WIDTH_M
    height_m: float = 1.56
    wheelbase_m: float = C.DEFAULT_WHEELBASE_M
    rear_axle_to_center_m: float = C.DEFAULT_REAR_AXLE_TO_CENTER_M

    def __post_init__(self) -> None:
        for name in ("length_m", "width_m", "height_m", "wheelbase_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"VehicleSpec.{name} must be a positive number, got {v}")
        if self.width_m > self.length_m:
            raise ValueError(f"VehicleSpec: width {self.width_m} m exceeds length {self.length_m} m "
                             "(length/width swapped?)")


@dataclass(frozen=True)
class GlobalOrigin:
    """Source-frame pose of the episode-local origin (the first ego pose).

    ``global = R(yaw_rad) @ local + (x_m, y_m)``; z is a plain offset.
    """

    x_m: float
    y_m: float
    z_m: float = 0.0
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        if not all(np.isfinite([self.x_m, self.y_m, self.z_m, self.yaw_rad])):
            raise ValueError("GlobalOrigin must be finite")


@dataclass(frozen=True)
class CameraCalibration:
    """Pinhole front camera. ``ego_from_camera`` is a row-major 4x4 (camera: x right, y down, z forward)."""

    name: str
    fx: float
    fy: float
    cx: float
    cy: float
    width_px: int
    height_px: int
    ego_from_camera: tuple[float, ...]
    distortion: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if len(self.ego_from_camera) != 16:
            raise ValueError("CameraCalibration.ego_from_camera must hold 16 values (row-major 4x4)")
        if self.fx <= 0 or self.fy <= 0 or self.width_px <= 0 or self.height_px <= 0:
            raise ValueError("CameraCalibration: focal lengths and image size must be positive")

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str | None) -> CameraCalibration | None:
        if not text:
            return None
        d = json.loads(text)
        d["ego_from_camera"] = tuple(d["ego_from_camera"])
        d["distortion"] = tuple(d.get("distortion", ()))
        return cls(**d)


@dataclass(frozen=True)
class EpisodeMeta:
    """What a converter knows about one episode; the writer completes the ``episodes`` row."""

    episode_id: str
    source: str
    source_dataset: str
    source_id: str
    log_id: str
    location: str
    start_timestamp_us: int
    origin: GlobalOrigin
    vehicle: VehicleSpec = field(default_factory=VehicleSpec)
    split: str = C.Split.UNASSIGNED.value  # the manifest counts it, and data cards dump those as YAML
    window_start_frame: int = 0
    tags: tuple[str, ...] = ()
    scenario: str = C.SCENARIO_UNLABELLED
    source_files: tuple[str, ...] = ()
    camera: CameraCalibration | None = None
    has_can: bool = False
    lineage: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_id(self.episode_id)
        if self.source not in C.SOURCES:
            raise ValueError(f"episode {self.episode_id}: unknown source {self.source!r}")
        if self.split not in C.SPLITS:
            raise ValueError(f"episode {self.episode_id}: unknown split {self.split!r}")
        if self.window_start_frame < 0:
            raise ValueError(f"episode {self.episode_id}: window_start_frame must be >= 0")
        if self.scenario not in C.SCENARIO_VALUES:
            raise ValueError(f"episode {self.episode_id}: unknown scenario {self.scenario!r}")
