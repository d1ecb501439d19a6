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
window grid) still count: a pose shifted by one window spacing is another place too.

*Copies* (Díaz & Fowlkes' repeated structure is a facade built twice, not a texture): brick,
window frames and dentils have look-alikes on every facade, a reused facade has in addition its
arrangement at the other place. A point is *copied* when a look-alike y of it and look-alikes y′,
y″ of two of its neighbours x′, x″ (``COPY_NEAR``–``COPY_FAR`` × the place radius from it) form
a triangle congruent to (x, x′, x″) within ``COPY_TOLERANCE`` × the place radius: three pairs
of one rigid map, where generic parts' look-alikes lie scattered over the model. A flagged point
stays *repeated* only with a copied point in its neighbourhood (the 3 × 3 × 3 grid cells of
side ``COPY_REGION`` × the place radius around it): a reused facade is repeated as a whole,
including its points whose twin the model lacks, and a unique facade of generic parts is not.
Measured on the realistic streets (``BENCH_STREET`` seeds 0–4, ground truth of which surface
each point lies on; ``scripts/bench/flags.py``): flagged are 91–96 % of the reused facades'
points (95–99 % looked alike) and 20–40 % of the unique facades' (27–52 % looked alike). Of
the 14 context photos of seeds 0–1 that cw's place check called ambiguous with no unique
support, 9 had most of their visible unique-facade points flagged (90 of 90 on a photo 81 %
unique) by the look-alike flag alone. The triangles are not required to be wide:
points above one another keep their distances under a stretch along the street (a facade of
the same floors and another bay pitch counts as a copy); requiring an angle of 30° at x
flagged 2–3 % fewer reused points and the place check then wrote 2 wrong poses on seeds 0–1
from the unflagged ones."""

from __future__ import annotations

import logging

import cv2
import numpy as np

from cwloc.nn import grid_counts, row_norms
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
_COPY_BLOCK = 2048  # points whose copy tests are vectorized at once
COPY_CANDIDATES = 4  # look-alike points kept per searched point, nearest descriptors first
COPY_NEIGHBOURS = 16  # neighbours x′ a point's copy is tested with
COPY_NEAR, COPY_FAR = 0.4, 1.0  # × the place radius: their distance from the point, beyond the
# periods of generic parts (window bays are 2.3–3.4 m, the place radius 3.7–4.3 m on the streets)
COPY_TOLERANCE = 0.02  # × the place radius: congruent triangles' sides agree within it
COPY_CELL = 0.2  # × the place radius: neighbours are drawn from one searched point per cell
COPY_REGION = 1 / 3  # × the place radius: the grid cells of a copied point's region


def repeated_points(
    alike: np.ndarray, look_alikes: np.ndarray, xyz: np.ndarray, radius: float
) -> np.ndarray:  # fmt: skip
    """(P,) bool: the point lies on structure repeated at another place: it looks alike
    (``alike``, ``look_alikes``: :func:`looks_alike`) with a copied point (:func:`copied`)
    in its region."""
    copy = copied(xyz, look_alikes, radius)
    region, _ = grid_counts(xyz[copy], np.zeros(int(copy.sum())), xyz, COPY_REGION * radius)
    repeated = alike & (region > 0)
    log.info("repeated structure: %d of %d points (%d look alike, %d copied)", repeated.sum(),
             len(xyz), alike.sum(), copy.sum())  # fmt: skip
    return repeated


def looks_alike(
    flann: cv2.flann_Index,
    descriptors: np.ndarray,
    view_point: np.ndarray,
    first_view: np.ndarray,
    xyz: np.ndarray,
    radius: float,
    checks: int = 64,
    progress: ProgressFn | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """((P,) bool: a look-alike stands at another place, smoothed; (P, COPY_CANDIDATES) the
    look-alikes of the points searched, −1 past the last and for the points not searched)."""
    num = len(xyz)
    k = min(SMOOTH_NEIGHBOURS, num)
    tree = cv2.flann_Index(xyz.astype(np.float32), {"algorithm": 1, "trees": 1})
    near, _ = tree.knnSearch(xyz.astype(np.float32), k, params={"checks": 4 * k})
    near = np.maximum(near, 0)
    need = int(np.argmax(np.arange(k + 1) / k >= SMOOTH_SHARE))  # repeated neighbours needed
    direct, searched = np.zeros(num, dtype=bool), np.zeros(num, dtype=bool)
    look_alikes = np.full((num, COPY_CANDIDATES), -1, np.int64)
    todo = np.arange(0, num, 2)
    while len(todo):
        look_alikes[todo] = _look_alike(flann, descriptors, view_point, first_view[todo],
                                        xyz[todo], xyz, radius, checks)  # fmt: skip
        direct[todo] = look_alikes[todo, 0] >= 0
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
    log.debug("look-alikes: %d directly, %d searched of %d", direct.sum(), searched.sum(), num)
    return hits >= need, look_alikes


def copied(xyz: np.ndarray, look_alikes: np.ndarray, radius: float) -> np.ndarray:
    """(P,) bool: the point's neighbourhood stands congruent at another place (module
    docstring). ``look_alikes``: (P, COPY_CANDIDATES) point ids, −1 for none."""
    have = np.flatnonzero(look_alikes[:, 0] >= 0)
    out = np.zeros(len(xyz), dtype=bool)
    if len(have) < 3:
        return out
    cell = np.floor(xyz[have] / (COPY_CELL * radius)).astype(np.int64)
    _, first = np.unique(cell, axis=0, return_index=True)
    pool = have[np.sort(first)]  # one searched point with look-alikes per cell
    tree = cv2.flann_Index(xyz[pool].astype(np.float32), {"algorithm": 1, "trees": 1})
    k = min(4 * COPY_NEIGHBOURS, len(pool))
    near, d2 = tree.knnSearch(xyz[have].astype(np.float32), k, params={"checks": 4 * k})
    dist = np.sqrt(np.maximum(d2, 0))
    ring = (near >= 0) & (dist >= COPY_NEAR * radius) & (dist <= COPY_FAR * radius)
    pos = np.argsort(~ring, axis=1, kind="stable")[:, :COPY_NEIGHBOURS]
    ring = np.take_along_axis(ring, pos, 1)
    nbr = np.where(ring, pool[np.maximum(np.take_along_axis(near, pos, 1), 0)], -1)
    tol = COPY_TOLERANCE * radius
    for s in range(0, len(have), _COPY_BLOCK):
        x, n = have[s : s + _COPY_BLOCK], nbr[s : s + _COPY_BLOCK]
        y, yn = look_alikes[x], look_alikes[np.maximum(n, 0)]  # (b, C), (b, K, C)
        ok_y, ok_n = y >= 0, (yn >= 0) & (n >= 0)[:, :, None]
        dx = row_norms(xyz[np.maximum(n, 0)] - xyz[x][:, None])  # (b, K) |x′ − x|
        dy = row_norms(xyz[np.maximum(yn, 0)][:, None] - xyz[np.maximum(y, 0)][:, :, None, None])
        # (b, C, K, C): |y′ − y| = |x′ − x| for the pair (x, y) and the pair (x′, y′)
        side = (np.abs(dy - dx[:, None, :, None]) < tol) & ok_y[:, :, None, None] & ok_n[:, None]
        rows, a = np.nonzero(side.any(3).sum(2) >= 2)  # (x, y) with two neighbours agreeing
        if not len(rows):
            continue
        # the agreeing pairs (x′, y′) of each (x, y), packed first: (m, A), A the most of a row
        agree = side[rows, a].reshape(len(rows), -1)  # (m, K·C)
        first = np.argsort(~agree, axis=1, kind="stable")[:, : agree.sum(1).max()]
        valid = np.take_along_axis(agree, first, 1)
        k, c = np.divmod(first, yn.shape[2])  # x′'s neighbour slot, y′'s look-alike slot
        m = np.arange(len(rows))[:, None]
        xr = xyz[np.maximum(n[rows][m, k], 0)]  # (m, A, 3)
        yr = xyz[np.maximum(yn[rows][m, k, c], 0)]
        # the third side |y″ − y′| = |x″ − x′|, for two pairs of distinct neighbours x′ ≠ x″
        third = (
            np.abs(
                row_norms(yr[:, :, None] - yr[:, None]) - row_norms(xr[:, :, None] - xr[:, None])
            )
            < tol
        )
        third &= valid[:, :, None] & valid[:, None] & (k[:, :, None] != k[:, None])
        out[x[rows[third.any((1, 2))]]] = True
    return out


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
    """(n, COPY_CANDIDATES) the look-alikes of each of ``views`` (each the first view of a
    point at ``view_xyz``), −1 past the last: distinct points farther than ``radius`` with a
    view within ``MAX_DISTANCE``, nearest descriptors first."""
    idx, d2 = flann.knnSearch(descriptors[views], NEIGHBOURS, params={"checks": checks})
    other = view_point[np.maximum(idx, 0)].astype(np.int64)
    far = np.linalg.norm(xyz[other] - view_xyz[:, None], axis=2) > radius
    ok = far & (idx >= 0) & (np.sqrt(np.maximum(d2, 0)) <= MAX_DISTANCE)
    earlier = np.triu(np.ones((NEIGHBOURS, NEIGHBOURS), dtype=bool), 1)  # [i, j]: i before j
    again = ((other[:, :, None] == other[:, None]) & ok[:, :, None] & earlier).any(1)
    ok &= ~again
    pos = np.argsort(~ok, axis=1, kind="stable")[:, :COPY_CANDIDATES]
    return np.where(np.take_along_axis(ok, pos, 1), np.take_along_axis(other, pos, 1), -1)
