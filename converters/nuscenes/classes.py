"""nuScenes category -> unified agent class: the one mapping every nuScenes-derived source uses.

The native nuScenes converter and the ScenarioNet importer (for nuScenes-derived scenarios,
whose tracks keep the nuScenes category in ``metadata.type``) both call :func:`agent_class`,
so one object gets one class whichever way it was converted.
"""

from __future__ import annotations

CLASS_MAP: tuple[tuple[str, str], ...] = (
    ("vehicle.bus", "bus"), ("vehicle.truck", "truck"), ("vehicle.trailer", "truck"),
    ("vehicle.construction", "truck"), ("vehicle.bicycle", "cyclist"), ("vehicle.motorcycle", "motorcyclist"),
    ("vehicle.", "vehicle"), ("human.pedestrian", "pedestrian"), ("animal", "animal"),
    ("movable_object.barrier", "barrier"), ("movable_object.trafficcone", "traffic_cone"),
)
"""nuScenes category prefix -> agent class (first match); anything else is ``other``."""


def agent_class(category: str) -> str:
    """Unified agent class of a nuScenes category name (``vehicle.car`` -> ``vehicle``)."""
    for prefix, cls in CLASS_MAP:
        stem = prefix.rstrip(".")
        if category == stem or category.startswith(stem + "."):
            return cls
    return "other"
