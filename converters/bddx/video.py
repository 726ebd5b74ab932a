"""BDD-X / BDD100K clip videos (MOV / MP4) read with OpenCV and resampled to the 10 Hz frame grid.

Frame k of the episode (time k * 100 ms from the clip start) takes the decoded video frame
nearest in time; that frame is stored as JPEG (the format's camera encoding) with its own time.
The videos hold inter-coded H.264 / MPEG-4 streams, which no JPEG can carry as they are, so each
kept frame is encoded once; frames between the kept ones are decoded (``grab``) but not converted.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mdnex import constants as C
from mdnex.errors import MdnexError

JPEG_QUALITY = 90
VIDEO_SUFFIXES = (".mov", ".mp4", ".MOV", ".MP4")


@dataclass(frozen=True)
class VideoFrames:
    """The 10 Hz frames of a clip: offsets from the clip start [us], JPEG bytes, and the stream's
    size [px], rate [frames/s] and decoded frame count."""

    offset_us: np.ndarray
    jpeg: list
    width_px: int
    height_px: int
    fps: float
    decoded: int


def find_video(folder: Path, name: str, video_id: str) -> Path | None:
    """The clip's file in ``folder``: the CSV's file name, else ``<video id>`` with a video suffix."""
    p = folder / name
    if name and p.is_file():
        return p
    for suf in VIDEO_SUFFIXES:
        q = folder / f"{video_id}{suf}"
        if q.is_file():
            return q
    return None


def read_video(path: Path, max_s: float | None = None, quality: int = JPEG_QUALITY) -> VideoFrames:
    """Decode ``path`` and keep the frame nearest each 10 Hz tick (up to ``max_s`` seconds)."""
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise MdnexError(path, "unreadable video (OpenCV cannot open it)")
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        if not (np.isfinite(fps) and 1.0 <= fps <= 240.0):
            raise MdnexError(path, f"unreadable video (frame rate {fps})")
        offsets, jpegs = [], []
        k = 0            # next 10 Hz tick
        i = 0            # index of the frame grab() is about to read
        width = height = 0
        while True:
            tick_s = k * C.DT_S
            if max_s is not None and tick_s > max_s + 1e-9:
                break
            want = int(round(tick_s * fps))
            ok = True
            while i <= want and ok:
                ok = cap.grab()
                i += 1
            if not ok:
                break
            ok, img = cap.retrieve()
            if not ok or img is None:
                raise MdnexError(path, f"undecodable video frame {i - 1}")
            height, width = img.shape[:2]
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
            if not ok:
                raise MdnexError(path, f"cannot encode frame {i - 1} as JPEG")
            offsets.append(int(round((i - 1) / fps * 1e6)))
            jpegs.append(buf.tobytes())
            k += 1
        if len(jpegs) < 2:
            raise MdnexError(path, f"unreadable video ({len(jpegs)} frames decoded)")
        return VideoFrames(np.asarray(offsets, np.int64), jpegs, int(width), int(height), fps, i)
    finally:
        cap.release()
