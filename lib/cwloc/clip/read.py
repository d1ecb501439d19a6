"""A clip's frames: a movie file OpenCV's ``VideoCapture`` decodes (with the timestamps it
reports, and the focal its container's metadata gives, ``metadata``), or an image sequence
(a folder of images, or a ``frame_%04d.png`` pattern)."""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from cwloc.errors import CwlocError
from cwloc.model.camera import Intrinsics
from cwloc.params import ClipParams
from cwloc.photo.read import read_photo

from .metadata import movie_intrinsics

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp")


@dataclass(frozen=True)
class Frame:
    """One frame used: its index in the clip, its time (seconds) and, in a sequence, its file."""

    index: int
    time: float
    file: str = ""

    @property
    def name(self) -> str:
        return frame_name(self.index)


def frame_name(index: int) -> str:
    """The name of frame ``index`` in pose files and results: ``frame_000123``."""
    return f"frame_{index:06d}"


@dataclass
class Clip:
    """The frames of ``path`` that ``ClipParams`` selects (range and step)."""

    path: Path
    kind: str  # movie | sequence
    fps: float
    width: int
    height: int
    files: list[Path]  # a sequence's images, in order (empty for a movie)
    count: int  # frames in the clip (a movie's count as its container states it)
    params: ClipParams
    intrinsics: Intrinsics | None = None  # a movie's camera from its metadata, if it has one

    @property
    def indices(self) -> range:
        last = self.count - 1 if self.params.last_frame < 0 else self.params.last_frame
        return range(self.params.first_frame, min(last, self.count - 1) + 1, self.params.frame_step)

    def frames(self, skip: set[int] = frozenset()) -> Iterator[tuple[Frame, np.ndarray | None]]:
        """(frame, greyscale image) in order; the image is None for the indices in ``skip``
        (done already) and the frame's time then the nominal index / fps."""
        if self.kind == "sequence":
            for i in self.indices:
                file = self.files[i]
                gray = None if i in skip else read_photo(file).gray
                yield Frame(i, i / self.fps, str(file)), gray
            return
        yield from self._movie_frames(skip)

    def _movie_frames(self, skip):
        cap = cv2.VideoCapture(str(self.path))
        wanted = set(self.indices)
        try:
            for i in range(self.indices.stop):
                if i not in wanted or i in skip:  # decoded only as far as the codec needs
                    if not cap.grab():
                        break
                    if i in wanted:
                        yield Frame(i, cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0), None
                    continue
                ok, bgr = cap.read()
                if not ok:  # the container's count was too high
                    break
                time = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
                yield Frame(i, time), cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
        finally:
            cap.release()


def open_clip(source: Path | str, params: ClipParams | None = None) -> Clip:
    """A movie file, a folder of images (in name order) or a printf pattern of image files
    (``frame_%04d.png``: the files it matches, in number order)."""
    params = ClipParams() if params is None else params
    text = str(source)
    path = Path(source)
    if re.search(r"%0?\d*d", path.name):
        files = _pattern_files(path)
    elif path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise CwlocError(f"{path}: no images in the folder ({', '.join(IMAGE_SUFFIXES)})")
    elif path.is_file():
        return _open_movie(path, params)
    else:
        raise CwlocError(f"{text}: no such movie file, image folder or frame pattern")
    first = read_photo(files[0]).gray
    clip = Clip(path, "sequence", params.fps, first.shape[1], first.shape[0], files, len(files),
                params)  # fmt: skip
    _check_range(clip)
    return clip


def _pattern_files(pattern: Path) -> list[Path]:
    folder = pattern.parent
    regex = re.compile(
        "^" + re.sub(r"%0?(\d*)d", lambda m: r"(\d+)", re.escape(pattern.name).replace(r"\%", "%"))
        + "$"
    )  # fmt: skip
    if not folder.is_dir():
        raise CwlocError(f"{folder}: no such folder (frame pattern {pattern.name})")
    numbered = []
    for p in folder.iterdir():
        m = regex.match(p.name)
        if m:
            numbered.append((int(m.group(1)), p))
    if not numbered:
        raise CwlocError(f"{pattern}: no file matches the frame pattern")
    return [p for _, p in sorted(numbered)]


def _open_movie(path: Path, params: ClipParams) -> Clip:
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise CwlocError(f"{path}: not a movie OpenCV can read (nor an image folder)")
        fps = cap.get(cv2.CAP_PROP_FPS) or params.fps
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        width, height = (
            int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
        )
    finally:
        cap.release()
    if count <= 0 or width <= 0:
        raise CwlocError(f"{path}: the movie has no frames OpenCV can decode")
    clip = Clip(path, "movie", float(fps), width, height, [], count, params,
                movie_intrinsics(path, width, height))  # fmt: skip
    _check_range(clip)
    return clip


def _check_range(clip: Clip) -> None:
    if clip.params.first_frame >= clip.count:
        raise CwlocError(f"{clip.path}: first frame {clip.params.first_frame} is beyond its "
                         f"{clip.count} frames")  # fmt: skip
