"""nuScenes converter: raw JSON tables, map expansion v1.3, CAN bus expansion, CAM_FRONT images."""

from mdnex.converters.nuscenes.convert import convert_nuscenes, scene_names

__all__ = ["convert_nuscenes", "scene_names"]
