"""Anytime resolution: SIFT passes from coarse to fine, each tried before the next is paid for.

A photo is first localized from SIFT on a small version of it (``coarse_image_size``,
``coarse_first_octave``: about 1k px, no upsampling, a JPEG decoded at 1/2–1/8 by DCT
scaling); the result is accepted only when the localizer calls it ``localized`` (the place
decision is clear and the inliers pass the sanity checks). Otherwise the next pass runs at
twice the size, up to the last pass, which is COLMAP's extraction as the database used it
(``max_image_size``, ``first_octave``). Each pass carries the 2D–3D matches of the passes
before it (:class:`MatchPool`), so a finer pass adds to the coarse evidence, including the
candidate places the coarse pass matched, instead of starting over.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from cwloc.params import LocalizeParams
from cwloc.photo.read import Features, Photo

GROWTH = 2  # each pass below the last doubles the size of the one before


@dataclass(frozen=True)
class SiftPass:
    """One extraction: the photo downscaled to ``max_image_size`` on its long side."""

    max_image_size: int
    first_octave: int
    max_features: int


def sift_passes(params: LocalizeParams, long_side: int) -> list[SiftPass]:
    """The passes for a photo whose long side is ``long_side`` px: the coarse pass and its
    doublings below ``max_image_size`` and below the photo's own size, then the last pass.
    A photo no larger than the coarse size gets the last pass alone: a coarse pass would
    only drop the upsampled octave, which on the generated 640 px photos costs 2.4× the
    centre error for 0.5 s of SIFT (benchmark section photo_camera)."""
    last = SiftPass(params.max_image_size, params.first_octave, params.max_features)
    sizes = []
    size = params.coarse_image_size
    while 0 < size < min(params.max_image_size, long_side):  # coarse passes downscale
        sizes.append(size)
        size *= GROWTH
    passes = [SiftPass(s, params.coarse_first_octave, params.max_features) for s in sizes]
    out, seen = [], set()
    for p in [*passes, last]:
        key = (min(p.max_image_size, long_side), p.first_octave)
        if key not in seen:
            seen.add(key)
            out.append(p)
    return out


def extract_pass(photo: Photo, sift: SiftPass, device: str, extract) -> tuple[Features, int]:
    """(features in the photo's pixels, DCT reduction r used to decode): ``extract`` is
    ``extract_gray`` or an extraction process's ``extract``."""
    gray, r = photo.downscaled(sift.max_image_size)
    feats = extract(gray, sift.max_features, sift.first_octave, sift.max_image_size, device)
    if r == 1:
        return feats, r
    return Features(feats.xy * r, feats.descriptors), r  # an r × r block per decoded pixel


@dataclass
class MatchPool:
    """The 2D–3D matches of the passes so far (photo pixels, descriptors, model points)."""

    xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    descriptors: np.ndarray = field(default_factory=lambda: np.zeros((0, 128), np.uint8))
    point: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def merge(self, feats: Features, desc: np.ndarray, matches):
        """(features, float descriptors, matches) of this pass with the earlier passes'
        matches of points it did not match itself appended; the pool then holds them all."""
        new = ~np.isin(self.point, matches.point)
        n = len(feats.xy)
        feats = Features(np.r_[feats.xy, self.xy[new]],
                         np.r_[feats.descriptors, self.descriptors[new]])  # fmt: skip
        desc = np.r_[desc, self.descriptors[new].astype(np.float32)]
        feature = np.r_[matches.feature, n + np.arange(int(new.sum()))].astype(np.int64)
        point = np.r_[matches.point, self.point[new]].astype(np.int64)
        counts = {**matches.counts, "reused_matches": int(new.sum())}
        matches = dataclasses.replace(matches, feature=feature, point=point, counts=counts)
        self.xy, self.descriptors, self.point = feats.xy[feature], feats.descriptors[feature], point
        return feats, desc, matches


@dataclass
class PassRecord:
    """What one pass did, for the result's JSON (``passes``) and the panel."""

    image_size: int  # long side SIFT ran at (px)
    first_octave: int
    max_features: int
    reduction: int  # JPEG DCT reduction of the decode (1 = full decode)
    device: str
    features: int = 0
    sift_seconds: float = 0.0
    seconds: float = 0.0  # the whole pass: decode, SIFT, matching, RANSAC, place check
    cpu_seconds: float = 0.0
    status: str = ""
    num_inliers: int = 0
    _start: tuple[float, float] = (0.0, 0.0)

    def start(self, cpu_time=time.process_time) -> None:
        """``cpu_time``: the CPU clock (``Localizer.cpu_time`` counts the extraction process)."""
        self._start = (time.perf_counter(), cpu_time())

    def stop(self, cpu_time=time.process_time) -> None:
        self.seconds = time.perf_counter() - self._start[0]
        self.cpu_seconds = cpu_time() - self._start[1]

    def to_json(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        del out["_start"]
        return {k: round(v, 6) if isinstance(v, float) else v for k, v in out.items()}
