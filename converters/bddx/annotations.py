"""The BDD-X annotation CSV (a Mechanical Turk export) and the split files, read as they are.

Columns: ``Input.Video`` (the clip's URL or path; its file name without extension is the video
id) and, for k = 1..15, ``Answer.<k>start``, ``Answer.<k>end`` [whole seconds from the clip
start], ``Answer.<k>action`` and ``Answer.<k>justification``. An action whose four cells are all
empty is no action. A defective action (some cells empty, a non-numeric time, end before start)
is skipped and reported as a :class:`Defect` naming the CSV line and the column; a row whose
cells are all empty is counted, not reported one by one.

Split files ``train.txt`` / ``val.txt`` / ``test.txt``: one ``<index>_<videoid>`` per line.
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

from mdnex.errors import MdnexError

MAX_ACTIONS = 15
VIDEO_COLUMN = "Input.Video"
FIELDS = ("start", "end", "action", "justification")
SPLIT_FILES = {"train": "train.txt", "val": "val.txt", "test": "test.txt"}
DEFECT_KINDS = ("cells_empty", "time_not_numeric", "end_before_start")
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,150}$")


def column(k: int, name: str) -> str:
    """The CSV column of field ``name`` of action ``k`` (1-based), e.g. ``Answer.3end``."""
    return f"Answer.{k}{name}"


@dataclass(frozen=True)
class Action:
    """One annotated action: a time span [s from the clip start], what the car does and why."""

    index: int            # 1..15, the CSV answer number
    start_s: float
    end_s: float
    action: str
    justification: str


@dataclass(frozen=True)
class Defect:
    """A skipped action: the CSV line, the column at fault, the kind (``DEFECT_KINDS``) and a reason."""

    line: int
    column: str
    kind: str
    message: str

    def __str__(self) -> str:
        return f"line {self.line}, column {self.column}: {self.message}"


@dataclass(frozen=True)
class ClipAnnotation:
    """One non-empty CSV row: a clip and its valid actions.

    ``record_id`` = ``<video id>-l<line>``: a video can be annotated in more than one row.
    """

    line: int
    video: str              # Input.Video as written
    video_id: str
    actions: tuple[Action, ...]

    @property
    def record_id(self) -> str:
        return f"{self.video_id}-l{self.line:05d}"

    @property
    def video_name(self) -> str:
        return PurePosixPath(self.video.split("?", 1)[0]).name


@dataclass
class AnnotationFile:
    """What :func:`read_annotations` found: clips, defects and the count of entirely empty rows."""

    path: Path
    clips: list[ClipAnnotation] = field(default_factory=list)
    defects: list[Defect] = field(default_factory=list)
    empty_rows: int = 0
    rows: int = 0

    def defect_counts(self) -> dict[str, int]:
        out = {k: 0 for k in DEFECT_KINDS}
        for d in self.defects:
            out[d.kind] += 1
        return out

    @property
    def n_actions(self) -> int:
        return sum(len(c.actions) for c in self.clips)


def _time(cell: str) -> float | None:
    try:
        v = float(cell.strip())
    except ValueError:
        return None
    return v if math.isfinite(v) and v >= 0 else None


def _action(k: int, cells: list[str], line: int) -> Action | Defect | None:
    start, end, action, why = (c.strip() for c in cells)
    if not (start or end or action or why):
        return None
    cols = [column(k, f) for f in FIELDS]
    for name, text in ((cols[0], start), (cols[1], end)):
        if text and _time(text) is None:
            return Defect(line, name, "time_not_numeric", f"time {text!r} is not a number of seconds")
    empty = [c for c, v in zip(cols, (start, end, action, why)) if not v]
    if empty:
        return Defect(line, empty[0], "cells_empty", f"empty cell{'s' if len(empty) > 1 else ''} "
                                                     f"{', '.join(empty)} in action {k}")
    s, e = _time(start), _time(end)
    if e < s:
        return Defect(line, cols[1], "end_before_start", f"end {end} s is before start {start} s")
    return Action(k, s, e, action, why)


def video_id_of(video: str) -> str:
    """The video id of an ``Input.Video`` cell: its file name without the extension."""
    name = PurePosixPath(video.strip().split("?", 1)[0]).name
    return name.rsplit(".", 1)[0] if "." in name else name


def read_annotations(path: str | Path) -> AnnotationFile:
    """Parse the annotation CSV; a defective action is skipped and reported, the rest is kept."""
    path = Path(path)
    out = AnnotationFile(path)
    try:
        f = open(path, encoding="utf-8-sig", newline="")
    except OSError as e:
        raise MdnexError(path, f"cannot read the annotation CSV ({e.strerror})") from None
    with f:
        reader = csv.reader(f)
        try:
            header = next(reader)
        except StopIteration:
            raise MdnexError(path, "empty file (no header row)") from None
        except (csv.Error, UnicodeDecodeError) as e:
            raise MdnexError(path, f"not a readable CSV ({e})") from None
        header = [h.strip() for h in header]
        if VIDEO_COLUMN not in header:
            raise MdnexError(path, f"no {VIDEO_COLUMN} column: not a BDD-X annotation CSV")
        where = {name: i for i, name in enumerate(header)}
        ks = [k for k in range(1, MAX_ACTIONS + 1) if all(column(k, f) in where for f in FIELDS)]
        if not ks:
            raise MdnexError(path, "no Answer.<k>start/end/action/justification columns")
        vi = where[VIDEO_COLUMN]
        while True:
            try:
                row = next(reader)
            except StopIteration:
                break
            except (csv.Error, UnicodeDecodeError) as e:
                raise MdnexError(f"{path}:{reader.line_num}", f"unreadable CSV row ({e})") from None
            line = reader.line_num
            out.rows += 1
            if not any(c.strip() for c in row):
                out.empty_rows += 1
                continue
            row = row + [""] * (len(header) - len(row))
            video = row[vi].strip()
            actions = []
            for k in ks:
                got = _action(k, [row[where[column(k, f)]] for f in FIELDS], line)
                if isinstance(got, Defect):
                    out.defects.append(got)
                elif got is not None:
                    actions.append(got)
            vid = video_id_of(video) if video else ""
            if not vid or not _ID.match(vid):
                out.defects.append(Defect(line, VIDEO_COLUMN, "cells_empty",
                                          f"no usable video id in {video!r}; the row's "
                                          f"{len(actions)} actions are skipped"))
                continue
            out.clips.append(ClipAnnotation(line, video, vid, tuple(actions)))
    return out


def read_splits(folder: str | Path) -> dict[str, str]:
    """{video id: split} from ``train.txt`` / ``val.txt`` / ``test.txt`` (``<index>_<videoid>`` lines).

    A missing file is an error naming it; a video listed in two different splits is an error too
    (its clips would leak between them)."""
    folder = Path(folder)
    out: dict[str, str] = {}
    for split, name in SPLIT_FILES.items():
        p = folder / name
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as e:
            raise MdnexError(p, f"cannot read the split file ({e.strerror})") from None
        for k, raw in enumerate(text.splitlines(), 1):
            s = raw.strip()
            if not s:
                continue
            index, sep, vid = s.partition("_")
            if not sep or not index.isdigit() or not vid:
                raise MdnexError(f"{p}:{k}", f"expected <index>_<videoid>, got {s!r}")
            have = out.get(vid)
            if have is not None and have != split:
                raise MdnexError(f"{p}:{k}", f"video {vid} is also listed in {SPLIT_FILES[have]}")
            out[vid] = split
    return out
