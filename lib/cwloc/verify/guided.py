"""Verification by guided matching with Lowe's binomial test (IJCV 2004, Sec. 7.4): of the n
model points a pose predicts visible, k are found in the photo; the pose holds when k is far
beyond the n·p matches chance would give.

*Predicted visible*: the points that the ``verify_images`` model cameras nearest the pose,
looking within ``verify_angle`` of its direction, saw from within ``verify_angle`` of its
ray, that project in front of the camera and inside the photo. The points the pose was
fitted to and their photo features are left out: they agree with the pose by construction
and are no evidence for it (``places.held_out``: the place check refits a pose on its
inliers on repeated structure, so that its inliers on unique structure are tested).

*Guided matching*: each such point's views are compared with the photo's features within
``verify_radius`` pixels of its projection; it is *found* when the nearest descriptor is
within the distance that only a share ``verify_chance`` of unrelated pairs reach (measured
per photo, below), each feature supporting one point at most.

*Chance*: under the null (the photo does not show the point) the features near a projection
are unrelated to it. Their descriptors are matched by accident with the probability q that
an unrelated pair is within that distance, measured per photo on the predicted points
against photo features drawn at random; point i, with m_i features in its radius, is found
by chance with p_i = 1 − (1 − q)^m_i. The count of chance matches is then Poisson-binomial,
and its tail beyond the mean is bounded by the binomial's with p = mean p_i (Hoeffding
1956, Theorem 4): ``p_value`` = P(Bin(n, p̄) ≥ k) bounds the chance of support this strong.
*Trials in photo cells* (``evidence``'s ``cell``; the place check passes one for a pose
fitted to matches on unique structure, ``places.trial_cell``): points whose projections
share a cell are matched to features whose descriptors are computed from the same pixels,
and where RANSAC aligned the model on the photo they are found together or not at all.
The point count's binomial assumes them independent and is far too small where the photo
resembles the model at one spot (realistic seed 5's negative n000: a shop sign with the
model's word in the model's font, TOYS, 17 points found around its 29 inliers, log10 p
−7.0 by points at a level of −4.3). A cell is found when any of its points is counted, by
chance with 1 − Π (1 − p_i) of its points; the cells are the independent trials.

Support is counted apart on points the model repeats at another place
(``LocIndex.point_repeated``) and on the others ("unique"): at a reused facade both twins
explain the repeated points, only the true place explains the unique ones. *Negative
evidence*: a place that predicts n unique points of which the photo shows k is ruled out
when k is improbably low at the rate r the decided place's points are found at:
P(Bin(n, r) ≤ k) (``log10_ruled_out``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cwloc.cw.index import LocIndex, csr
from cwloc.model.camera import Intrinsics, projection_center
from cwloc.nn import best_per, gather, grid_counts, row_norms
from cwloc.params import LocalizeParams

CHANCE_DRAWS = 4000  # (predicted view, photo feature) pairs drawn at random to measure q
NEIGHBOURHOOD = 0.25  # × the place radius: grid cells of a unique match's neighbourhood
_PAIR_BLOCK = 1 << 15  # (view, feature) pairs whose descriptor distances are computed at once


def log_binom_pmf(n: int, p: float) -> np.ndarray:
    """log P(Bin(n, p) = j) for j = 0..n."""
    j = np.arange(n + 1)
    log_choose = np.r_[0.0, np.cumsum(np.log(np.arange(n, 0, -1)) - np.log(np.arange(1, n + 1)))]
    p = min(max(p, 1e-300), 1 - 1e-16)
    return log_choose + j * math.log(p) + (n - j) * math.log1p(-p)


def log10_binom_sf(k: int, n: int, p: float) -> float:
    """log10 P(Bin(n, p) ≥ k), summed in log space (no underflow)."""
    if k <= 0:
        return 0.0
    if k > n:
        return -math.inf
    tail = log_binom_pmf(n, p)[k:]
    top = tail.max()
    return min(0.0, (top + math.log(np.exp(tail - top).sum())) / math.log(10))


def log10_binom_cdf(k: int, n: int, p: float) -> float:
    """log10 P(Bin(n, p) ≤ k)."""
    if k >= n:
        return 0.0
    head = log_binom_pmf(n, p)[: k + 1]
    top = head.max()
    return min(0.0, (top + math.log(np.exp(head - top).sum())) / math.log(10))


@dataclass
class Support:
    """Guided-matching support on one kind of structure (unique or repeated)."""

    predicted: int  # points predicted visible (the pose's own inliers left out)
    found: int  # of those, matched in the photo near their projection
    support: int  # of those, counted: on unique structure, by features no other place claims
    expected: float  # matches chance would give: Σ p_i
    log10_p: float  # log10 P(chance gives ≥ support), the binomial bound (module docstring)
    cells: int = 0  # photo cells the predicted points fall in: the test's trials
    cell_support: int = 0  # of those, cells with a counted match

    @property
    def rate(self) -> float:
        return self.found / self.predicted if self.predicted else 0.0

    def log10_ruled_out(self, rate: float) -> float:
        """log10 P(≤ found of predicted at ``rate``): small when this place predicts
        structure the photo does not show (negative evidence)."""
        return log10_binom_cdf(self.found, self.predicted, rate) if self.predicted else 0.0

    def to_json(self) -> dict:
        return {
            "predicted": self.predicted,
            "support": self.support,
            "found": self.found,
            "expected": round(self.expected, 3),
            "p_value": 10**self.log10_p,
            "log10_p": round(self.log10_p, 2),
            "cells": self.cells,
            "cell_support": self.cell_support,
        }


@dataclass
class Prediction:
    """What a pose predicts: the points visible (module docstring), one model view of each
    (from the nearest model camera that saw it), their projections, and the photo features
    the guided matching accepts for any of them (``claimed``)."""

    points: np.ndarray
    views: np.ndarray
    uv: np.ndarray
    threshold: float = 0.0  # descriptor distance guided matching accepts
    chance: float = 1.0  # q: an unrelated descriptor pair within that distance
    claimed: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


@dataclass
class Evidence:
    unique: Support
    repeated: Support


def predict(
    index: LocIndex, cam_from_world: np.ndarray, intrinsics: Intrinsics, p: LocalizeParams
) -> Prediction:
    """The points the pose predicts visible inside the photo (module docstring)."""
    centers, axes = index.camera_centers, index.camera_axes
    center, axis = projection_center(cam_from_world), cam_from_world[2, :3]
    cos_max = math.cos(math.radians(p.verify_angle))
    near = np.flatnonzero(axes @ axis >= cos_max)
    near = near[np.argsort(row_norms(centers[near] - center))[: p.verify_images]]
    values, starts = index.image_views  # the nearest camera's views first
    lo, hi = starts[near], starts[near + 1]
    views = np.concatenate([values[:0]] + [values[a:b] for a, b in zip(lo, hi, strict=True)])
    view_point = index.model.view_point[views]
    xyz = index.model.xyz[view_point]
    to_pose = center - xyz
    to_model = np.repeat(centers[near], hi - lo, axis=0) - xyz  # each view's camera
    cos = np.einsum("ij,ij->i", to_pose, to_model) / np.maximum(
        row_norms(to_pose) * row_norms(to_model), 1e-12
    )
    seen = np.flatnonzero(cos >= cos_max)
    # each point once, with its first view: sorted (point, position) keys, a plain sort of
    # distinct int64 (4× np.unique's stable argsort on ~35k views)
    key = np.sort(view_point[seen].astype(np.int64) * len(seen) + np.arange(len(seen)))
    point, at = np.divmod(key, max(len(seen), 1))
    first = np.r_[True, point[1:] != point[:-1]] if len(key) else np.zeros(0, bool)
    points, views = point[first], views[seen[at[first]]]
    cam = index.model.xyz[points] @ cam_from_world[:, :3].T + cam_from_world[:, 3]
    front = cam[:, 2] > 0
    points, views, cam = points[front], views[front], cam[front]
    if len(views) == 0:
        return Prediction(points, views, np.zeros((0, 2)))
    uv = np.asarray(intrinsics.to_pycolmap().img_from_cam(cam), np.float64)
    inside = (uv >= 0).all(1) & (uv[:, 0] < intrinsics.width) & (uv[:, 1] < intrinsics.height)
    points, views, uv = points[inside].astype(np.int64), views[inside], uv[inside]
    rng = np.random.default_rng(p.seed)
    keep = []
    for kind in (index.point_repeated[points], ~index.point_repeated[points]):
        ids = np.flatnonzero(kind)
        keep.append(ids if len(ids) <= p.verify_points else
                    np.sort(rng.choice(ids, p.verify_points, replace=False)))  # fmt: skip
    keep = np.sort(np.concatenate(keep))
    return Prediction(points[keep], views[keep], uv[keep])


def _pairs(uv: np.ndarray, xy: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """All (projection, feature) pairs closer than ``radius`` pixels: a grid of cells of that
    size, each projection's 3 × 3 cells gathered at once."""
    if len(uv) == 0 or len(xy) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    cell = np.floor(xy / radius).astype(np.int64)
    cols, rows = int(cell[:, 0].max()) + 3, int(cell[:, 1].max()) + 3
    key = (cell[:, 1] + 1) * cols + cell[:, 0] + 1
    features, starts = csr(key, np.arange(len(xy)), rows * cols)
    pc = np.clip(np.floor(uv / radius).astype(np.int64) + 1, 1, [cols - 2, rows - 2])
    keys = np.concatenate([(pc[:, 1] + dy) * cols + pc[:, 0] + dx
                           for dy in (-1, 0, 1) for dx in (-1, 0, 1)])  # fmt: skip
    feat, owner = gather(features, starts, keys)
    proj = np.tile(np.arange(len(uv)), 9)[owner]
    close = row_norms(xy[feat] - uv[proj]) < radius
    return proj[close], feat[close]


def _distances(a: np.ndarray, b: np.ndarray, ia: np.ndarray, ib: np.ndarray) -> np.ndarray:
    """‖a[ia] − b[ib]‖ of uint8 descriptors, in blocks (integer arithmetic: a gather of
    128-byte rows, twice as fast as float32 ones on a million views; int32 sums are exact,
    128 · 255² < 2³¹)."""
    out = np.empty(len(ia), np.float32)
    for s in range(0, len(ia), _PAIR_BLOCK):
        d = a[ia[s : s + _PAIR_BLOCK]].astype(np.int16) - b[ib[s : s + _PAIR_BLOCK]]
        out[s : s + _PAIR_BLOCK] = np.sqrt(np.einsum("ij,ij->i", d, d, dtype=np.int32))
    return out


@dataclass
class GuidedMatches:
    """Guided matching of a prediction to the photo."""

    found: np.ndarray  # (n,) bool per predicted point: matched
    feature: np.ndarray  # (n,) its feature (−1 when not matched)
    repeated_features: np.ndarray  # the features matched to points on repeated structure
    within: np.ndarray  # (n,) photo features within the radius of its projection


def guided_matches(
    index: LocIndex, pred: Prediction, photo_xy: np.ndarray, photo_desc: np.ndarray,
    features: np.ndarray, p: LocalizeParams,
) -> GuidedMatches:  # fmt: skip
    """Match each predicted point to ``features`` near its projection; the closest pairs,
    one per feature and per point; ``pred.claimed`` gets every feature accepted."""
    proj, feat = _pairs(pred.uv, photo_xy[features], p.verify_radius)
    feat = features[feat]
    dist = _distances(index.model.descriptors, photo_desc, pred.views[proj], feat)
    ok = dist <= pred.threshold
    pred.claimed = np.union1d(pred.claimed, feat[ok])
    f, j, _ = best_per(feat[ok], proj[ok], dist[ok])
    feature = np.full(len(pred.points), -1, np.int64)
    feature[j] = f
    within = np.bincount(proj, minlength=len(pred.points))
    repeated = f[index.point_repeated[pred.points[j]]]
    return GuidedMatches(feature >= 0, feature, repeated, within)


def claim_around(
    anchors: np.ndarray, photo_xy: np.ndarray, cell: float, count: int
) -> np.ndarray:  # fmt: skip
    """The photo features with at least ``count`` of the ``anchors`` (features a place
    explains: its inliers and its guided matches on repeated structure) in the 3 × 3 grid
    cells of side ``cell`` around them: the region the place explains, including its reused
    facade's points that the model holds at the twin only. A count, not one anchor: a
    pose's chance matches are scattered over the photo and rarely stand together."""
    if len(anchors) == 0:
        return anchors
    cells = np.floor(photo_xy / cell).astype(np.int64) + 1
    shape = cells.max(0) + 2
    grid = np.zeros((shape[1], shape[0]), np.int64)
    np.add.at(grid, (cells[anchors, 1], cells[anchors, 0]), 1)
    padded = np.pad(grid, 1)
    near = sum(padded[1 + dy : 1 + dy + shape[1], 1 + dx : 1 + dx + shape[0]]
               for dy in (-1, 0, 1) for dx in (-1, 0, 1))  # fmt: skip
    return np.flatnonzero(near[cells[:, 1], cells[:, 0]] >= count)


def measure_chance(
    index: LocIndex, pred: Prediction, photo_desc: np.ndarray, features: np.ndarray,
    p: LocalizeParams,
) -> None:  # fmt: skip
    """Set ``pred.threshold`` and ``pred.chance`` from ``CHANCE_DRAWS`` pairs of a predicted
    view and a photo feature drawn at random: the threshold is the ``verify_chance``
    quantile of half the pairs; q is measured on the other half, as an upper bound (hits + 1
    + 2√(hits + 1), about 98 % one-sided for Poisson counts) so the p-values stay bounds."""
    if len(pred.views) == 0 or len(features) == 0:
        return
    rng = np.random.default_rng(p.seed)
    ia = pred.views[rng.integers(0, len(pred.views), CHANCE_DRAWS)]
    ib = features[rng.integers(0, len(features), CHANCE_DRAWS)]
    dist = _distances(index.model.descriptors, photo_desc, ia, ib)
    half = CHANCE_DRAWS // 2
    pred.threshold = float(np.quantile(dist[:half], p.verify_chance))
    hits = int((dist[half:] <= pred.threshold).sum())
    pred.chance = min(1.0, (hits + 1 + 2 * math.sqrt(hits + 1)) / half)


def evidence(
    index: LocIndex, pred: Prediction, matches: GuidedMatches, fitted: np.ndarray,
    others_claimed: np.ndarray, cell: float = 0.0, repeated: np.ndarray | None = None,
) -> Evidence:  # fmt: skip
    """Support on unique and on repeated structure, the points in ``fitted`` (the pose's
    inliers) left out. On unique structure only *exclusive* matches count: their feature is
    not in ``others_claimed`` (accepted for another place's points, see
    :func:`claim_around`) and most predicted points within ``NEIGHBOURHOOD`` × the place
    radius are unique too. Both catch structure the model repeats although its flag missed
    it (an unflagged point amid a reused facade); both only remove matches, so the bound
    still holds. With ``cell`` > 0 the binomial tests count photo cells of that side, not
    points (:func:`_support`). ``repeated`` (per predicted point) replaces the index's flag
    (``LocIndex.point_repeated``) as what is repeated structure: the clip's pooled decision
    takes it relative to the places it decides between (``clip.pool``)."""
    flag = index.point_repeated[pred.points] if repeated is None else repeated
    keep = ~np.isin(pred.points, fitted)
    found = matches.found[keep]
    repeated = flag[keep]
    exclusive = found & ~repeated & ~np.isin(matches.feature[keep], others_claimed)
    amid = np.flatnonzero(exclusive)
    if len(amid):
        at = index.model.xyz[pred.points[keep][amid]]
        exclusive[amid[repeated_share(index, pred.points, flag, at) >= 0.5]] = False
    p_i = 1.0 - (1.0 - pred.chance) ** matches.within[keep]
    cells = _cells(pred.uv[keep], cell) if cell > 0 else np.arange(int(keep.sum()))
    return Evidence(
        _support(found[~repeated], exclusive[~repeated], p_i[~repeated], cells[~repeated]),
        _support(found[repeated], found[repeated], p_i[repeated], cells[repeated]),
    )


def _cells(uv: np.ndarray, side: float) -> np.ndarray:
    """The photo cell of side ``side`` px each projection falls in (an int64 key)."""
    ij = np.floor(uv / side).astype(np.int64)
    return ij[:, 0] * (1 << 32) + ij[:, 1]


def repeated_share(
    index: LocIndex, around: np.ndarray, repeated: np.ndarray, at: np.ndarray
) -> np.ndarray:  # fmt: skip
    """Share of repeated points (``repeated``, per point of ``around``) among ``around``
    near each position of ``at``: in the 3 × 3 × 3 grid cells of side ``NEIGHBOURHOOD`` ×
    the place radius around it (0 where there are none)."""
    total, flagged = grid_counts(index.model.xyz[around], repeated, at,
                                 NEIGHBOURHOOD * index.place_radius)  # fmt: skip
    return flagged / np.maximum(total, 1)


def _support(found: np.ndarray, counted: np.ndarray, p_i: np.ndarray, cells: np.ndarray) -> Support:
    """The support and its binomial bound, over *cells*: the predicted points that share a
    photo cell are one trial, found when any of them is counted, by chance with
    1 − Π (1 − p_i) of its points. Points closer than a SIFT descriptor's footprint are not
    independent trials: their descriptors are computed from the same pixels, so a photo
    that resembles the model at one spot (a look-alike shop sign: the same word in the same
    font) matches all of them at once; cells are independent trials, the bound holds for
    them (Hoeffding 1956)."""
    n, k = len(found), int(counted.sum())
    expected = float(p_i.sum())
    if not n:
        return Support(0, 0, 0, 0.0, 0.0)
    keys, cell = np.unique(cells, return_inverse=True)
    if len(keys) == n:  # a cell per point: the points' own test
        return Support(n, int(found.sum()), k, expected, log10_binom_sf(k, n, expected / n), n, k)
    stay = np.bincount(cell, np.log1p(-np.minimum(p_i, 1.0 - 1e-12)), minlength=len(keys))
    p_cell = -np.expm1(stay)
    hit = int(np.count_nonzero(np.bincount(cell, counted, minlength=len(keys))))
    log10_p = log10_binom_sf(hit, len(keys), float(p_cell.mean()))
    return Support(n, int(found.sum()), k, expected, log10_p, len(keys), hit)
