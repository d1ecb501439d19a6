"""Repeated structure in the model: points whose look-alike stands at another place.

A point is *repeated* when some view of another point farther than the place radius has a
descriptor within ``MAX_DISTANCE`` of one of its views (a reused facade's texture). The flag
is then smoothed over each point's ``SMOOTH_NEIGHBOURS`` nearest 3D neighbours, so a reused
facade is repeated as a whole, including the points whose twin the model lacks.

The constants were chosen on the realistic street family (``cwloc_scenes.street``,
``BENCH_STREET`` seeds 0–4, ground truth of which surface each point lies on): on real-looking
facades, unrelated window designs share generic window parts, so at 150 (the poster scene's
choice) 47–75 % of the points of *unique* facades were flagged, against 98–100 % of reused
ones. Look-alikes of a reused facade's points lie at a median distance of 92–99, those of a
unique facade's points on other facades at 113–124 (10 % quantiles 44–54 against 75–89). At
120 and smoothed over 32 neighbours at share 0.3, 28–56 % (median 40 %) of unique-facade
points stay flagged and 95–97 % of reused-facade points. Look-alikes on the same facade (a
window grid) still count: a pose shifted by one window spacing is another place too."""

from __future__ import annotations

import logging

import cv2
import numpy as np

from cwloc.progress import ProgressFn

log = logging.getLogger(__name__)

MAX_DISTANCE = 120.0  # descriptor distance (COLMAP's uint8 RootSIFT scale) of a look-alike
NEIGHBOURS = 16  # views searched per point
SMOOTH_NEIGHBOURS = 32  # 3D neighbours of the smoothing
SMOOTH_SHARE = 0.3  # a point is on repeated structure if this share of its neighbours is
# The look-alike search (28 s of CPU on 225k points of the 1M-view scene) is run lazily: first
# for every other point, then in rounds of this share of the points, for the points in the most
# undecided neighbourhoods, until every point's flag is decided; the flags are those of the
# search of every point, bit for bit. 85 % of the points are searched on the 1M-view scene.
ROUND = 0.05


def repeated_points(
    flann: cv2.flann_Index,
    descriptors: np.ndarray,
    view_point: np.ndarray,
    first_view: np.ndarray,
    xyz: np.ndarray,
    radius: float,
    checks: int = 64,
    progress: ProgressFn | None = None,
) -> np.ndarray:
    """(P,) bool: the point lies on structure repeated at another place."""
    num = len(xyz)
    k = min(SMOOTH_NEIGHBOURS, num)
    tree = cv2.flann_Index(xyz.astype(np.float32), {"algorithm": 1, "trees": 1})
    near, _ = tree.knnSearch(xyz.astype(np.float32), k, params={"checks": 4 * k})
    near = np.maximum(near, 0)
    need = int(np.argmax(np.arange(k + 1) / k >= SMOOTH_SHARE))  # repeated neighbours needed
    direct, searched = np.zeros(num, dtype=bool), np.zeros(num, dtype=bool)
    todo = np.arange(0, num, 2)
    while len(todo):
        direct[todo] = _look_alike(flann, descriptors, view_point, first_view[todo], xyz[todo],
                                   xyz, radius, checks)  # fmt: skip
        searched[todo] = True
        known = searched[near]
        hits = (known & direct[near]).sum(1)
        undecided = (hits < need) & (hits + k - known.sum(1) >= need)
        score = np.bincount(near[undecided].ravel(), minlength=num)
        score[searched] = 0
        n = min(max(1, int(ROUND * num)), int(np.count_nonzero(score)))
        todo = np.sort(np.argpartition(-score, n - 1)[:n]) if n else todo[:0]
        if progress is not None:
            progress(f"{searched.mean():.0%} of the points searched", 1.0 - undecided.mean())
    smoothed = hits >= need
    log.info("repeated structure: %d of %d points (%d directly; %d searched)", smoothed.sum(),
             num, direct.sum(), searched.sum())  # fmt: skip
    return smoothed


def _look_alike(
    flann: cv2.flann_Index,
    descriptors: np.ndarray,
    view_point: np.ndarray,
    views: np.ndarray,
    view_xyz: np.ndarray,
    xyz: np.ndarray,
    radius: float,
    checks: int,
) -> np.ndarray:
    """Whether some view of another point farther than ``radius`` has a descriptor within
    ``MAX_DISTANCE`` of each of ``views`` (each the first view of a point at ``view_xyz``)."""
    idx, d2 = flann.knnSearch(descriptors[views], NEIGHBOURS, params={"checks": checks})
    other = view_point[np.maximum(idx, 0)]
    far = np.linalg.norm(xyz[other] - view_xyz[:, None], axis=2) > radius
    return (far & (idx >= 0) & (np.sqrt(np.maximum(d2, 0)) <= MAX_DISTANCE)).any(1)
