"""Which closed-loop episodes get their front camera rendered, and the fallback when one cannot be.

An episode converted from ``mdnex synth`` output carries, in ``lineage_json["render"]``, what
the renderer that made its logged images needs (``synth.json["render"]`` of the scene). The
closed-loop rollout draws such an episode's camera at the simulated state with the renderer its
caller hands it (:class:`mdnex.synth.render.EpisodeRenderer`); every other episode, and one whose
frames cannot be drawn, gets the logged images.
"""

from __future__ import annotations

import json
import warnings

from mdnex.errors import MdnexError
from mdnex.sim.observation import CAMERA_SOURCES

RENDER_KEY = "render"
"""The lineage key of an episode's render reference (copied from ``synth.json["render"]``)."""
CAMERA_LOGGED, CAMERA_RENDERED = CAMERA_SOURCES
"""``camera_source`` of a closed-loop result: the logged images, or frames rendered at the simulated state."""


class RenderFallbackWarning(UserWarning):
    """A synthetic episode's camera falls back to the logged images (broken or missing render reference)."""


def _lineage(meta: dict) -> dict:
    text = meta.get("lineage_json")
    if not isinstance(text, str) or not text:
        return {}
    try:
        d = json.loads(text)
    except ValueError:
        return {}
    return d if isinstance(d, dict) else {}


def render_reference(meta: dict) -> dict | None:
    """The episode row's render reference (``lineage_json["render"]``), or None."""
    return _lineage(meta).get(RENDER_KEY)


def is_synthetic(meta: dict) -> bool:
    """An episode of ``mdnex synth`` data: a render reference, a ``synth`` source dataset or a ``synthetic`` tag."""
    if RENDER_KEY in _lineage(meta):
        return True
    tags = meta.get("tags")
    tags = list(tags) if tags is not None and not isinstance(tags, (str, float)) else []
    return "synth" in str(meta.get("source_dataset") or "") or "synthetic" in tags


def has_render_camera(meta: dict) -> bool:
    """True when the episode's closed-loop camera is rendered: it is synthetic and its product has images.

    (A WOMD scenario has no camera; its reference says so with ``camera: null``.)"""
    if not is_synthetic(meta):
        return False
    ref = render_reference(meta)
    return not (isinstance(ref, dict) and "camera" in ref and ref["camera"] is None)


_WARNED: set = set()


def warn_fallback(episode_id: str, error: BaseException, key=None) -> None:
    """One :class:`RenderFallbackWarning` per episode (``key``, default its id) and process: the
    episode's closed-loop camera falls back to the logged images."""
    key = episode_id if key is None else key
    if key in _WARNED:
        return
    _WARNED.add(key)
    msg = str(error) if isinstance(error, MdnexError) else \
        f"episode {episode_id}: cannot render its camera ({type(error).__name__}: {error})"
    warnings.warn(f"{' '.join(msg.split())}; the closed-loop camera falls back to the logged images",
                  RenderFallbackWarning, stacklevel=3)


__all__ = ["RenderFallbackWarning", "render_reference", "has_render_camera", "is_synthetic", "warn_fallback",
           "RENDER_KEY", "CAMERA_LOGGED", "CAMERA_RENDERED"]
