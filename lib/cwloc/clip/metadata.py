"""A movie's focal length from its container: the QuickTime File Format metadata item
``com.apple.quicktime.camera.focal_length.35mm_equivalent`` (Apple's AVFoundation key, written
by iPhones; QuickTime File Format, "Metadata": a ``meta`` atom's ``keys`` and ``ilst``, at the
movie's or a track's level). It is the one focal a movie container carries in a documented
tag: ISO/IEC 14496-12 (MP4) defines none, Android's recorder writes none, Matroska has none,
and OpenCV's ``VideoCapture`` exposes none. Only the atoms on the way are read (``moov``, its
``trak`` and ``udta``), not the media data."""

from __future__ import annotations

import logging
import math
import re
import struct
from collections.abc import Iterator
from pathlib import Path

from cwloc.model.camera import Intrinsics

log = logging.getLogger(__name__)

FOCAL_35MM_KEY = "com.apple.quicktime.camera.focal_length.35mm_equivalent"
FILM_DIAGONAL_MM = math.hypot(36.0, 24.0)  # 35 mm film's frame: the 35 mm equivalent's base
MAX_MOOV = 64 << 20  # bytes: a movie atom larger than this is not read
UTF8, UTF16, INT, UINT, FLOAT32, FLOAT64 = 1, 2, 21, 22, 23, 24  # ilst data types


def movie_intrinsics(path: Path, width: int, height: int) -> Intrinsics | None:
    """SIMPLE_PINHOLE of the movie's 35 mm-equivalent focal (the frame's diagonal against
    35 mm film's), principal point at the centre; None when the movie carries none."""
    try:
        focal_35mm = movie_focal_35mm(path)
    except OSError as err:
        log.info("%s: metadata not read (%s)", path, err)
        return None
    if focal_35mm is None or not focal_35mm > 0:
        return None
    focal = focal_35mm * math.hypot(width, height) / FILM_DIAGONAL_MM
    log.info("%s: %.2f mm (35 mm equivalent) in its metadata: focal %.1f px", path.name,
             focal_35mm, focal)  # fmt: skip
    return Intrinsics("SIMPLE_PINHOLE", width, height, (focal, width / 2, height / 2))


def movie_focal_35mm(path: Path) -> float | None:
    """The movie's ``FOCAL_35MM_KEY`` value in mm, or None (not a QuickTime / MP4 file, or
    no such item)."""
    moov = _read_moov(path)
    if moov is None:
        return None
    metas = [(s, e) for kind, s, e in _atoms(moov, 0, len(moov)) if kind == b"meta"]
    for kind, s, e in _atoms(moov, 0, len(moov)):
        if kind in (b"trak", b"udta"):
            metas += [(s2, e2) for k2, s2, e2 in _atoms(moov, s, e) if k2 == b"meta"]
    for start, end in metas:
        value = _meta_items(moov, start, end).get(FOCAL_35MM_KEY)
        if value is not None:
            return value
    return None


def _read_moov(path: Path) -> bytes | None:
    """The payload of the file's top-level ``moov`` atom (seeking past the others)."""
    with open(path, "rb") as f:
        size = f.seek(0, 2)
        pos = 0
        while pos + 8 <= size:
            f.seek(pos)
            head = f.read(16)
            length, kind = struct.unpack_from(">I4s", head)
            header = 8
            if length == 1 and len(head) == 16:
                length, header = struct.unpack_from(">Q", head, 8)[0], 16
            elif length == 0:
                length = size - pos
            if length < header or not kind.isalnum():
                return None  # not an atom: not a QuickTime / MP4 file
            if kind == b"moov":
                if length - header > MAX_MOOV:
                    return None
                f.seek(pos + header)
                return f.read(length - header)
            pos += length
    return None


def _atoms(data: bytes, start: int, end: int) -> Iterator[tuple[bytes, int, int]]:
    """(type, payload start, end) of the atoms in ``data[start:end]``."""
    pos = start
    while pos + 8 <= end:
        length, kind = struct.unpack_from(">I4s", data, pos)
        header = 8
        if length == 1 and pos + 16 <= end:
            length, header = struct.unpack_from(">Q", data, pos + 8)[0], 16
        elif length == 0:
            length = end - pos
        if length < header or pos + length > end:
            return
        yield kind, pos + header, pos + length
        pos += length


def _meta_items(data: bytes, start: int, end: int) -> dict[str, float]:
    """The numeric values of a ``meta`` atom's items by key (``keys`` names them, ``ilst``
    holds them, each item's type its 1-based key index)."""
    if data[start + 4 : start + 8] != b"hdlr":  # ISO's meta is a full box: version, flags
        start += 4
    children = {kind: (s, e) for kind, s, e in _atoms(data, start, end)}
    if b"keys" not in children or b"ilst" not in children:
        return {}
    s, e = children[b"keys"]
    count = struct.unpack_from(">I", data, s + 4)[0] if s + 8 <= e else 0
    keys, pos = [], s + 8
    for _ in range(count):
        if pos + 8 > e:
            break
        length = struct.unpack_from(">I", data, pos)[0]
        if length < 8:
            break
        keys.append(data[pos + 8 : pos + length].decode("utf-8", "replace"))
        pos += length
    out = {}
    for kind, s, e in _atoms(data, *children[b"ilst"]):
        index = int.from_bytes(kind, "big") - 1
        for k2, s2, e2 in _atoms(data, s, e):
            if k2 == b"data" and 0 <= index < len(keys) and e2 - s2 >= 8:
                value = _value(int.from_bytes(data[s2 + 1 : s2 + 4], "big"), data[s2 + 8 : e2])
                if value is not None:
                    out[keys[index]] = value
    return out


def _value(kind: int, raw: bytes) -> float | None:
    """A data atom's value as a number: text such as "26.00mm", or a big-endian number."""
    if kind in (UTF8, UTF16):
        text = raw.decode("utf-8" if kind == UTF8 else "utf-16-be", "replace")
        m = re.search(r"[-+]?\d+(?:\.\d*)?", text)
        return float(m.group()) if m else None
    if kind == FLOAT32 and len(raw) == 4:
        return struct.unpack(">f", raw)[0]
    if kind == FLOAT64 and len(raw) == 8:
        return struct.unpack(">d", raw)[0]
    if kind in (INT, UINT) and 1 <= len(raw) <= 8:
        return float(int.from_bytes(raw, "big", signed=kind == INT))
    return None
