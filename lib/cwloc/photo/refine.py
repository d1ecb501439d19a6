"""Full-resolution refinement of a pose accepted from a coarse SIFT pass (issue #13): SIFT on
small crops of the full photo around the pose's inliers, guided matching of the model points to
those features near their projections (Lowe's verification, IJCV 2004, Sec. 7.4:
:mod:`cwloc.verify.guided`), then the pose refined (:func:`refine_pose`) on those matches and on
the coarse inliers whose points they did not match again.

A coarse pass (about 1k px, no upsampled octave) localizes a 6 MP photo from keypoints about
3× coarser than those the model was built from. The crops, ``refine_megapixels`` of SIFT's
input in all, add full-resolution matches at a small share of full-resolution SIFT's cost.
They are the cells of a grid of ``CROP`` px holding the most inliers in each region of the
photo, so they spread over it as its inliers do (a pose fitted to one corner of a photo is
poorly constrained); each is a ``CROP`` × ``CROP`` window centred on its cell's inliers.
Features within ``MARGIN`` px of a crop's inner edge are dropped (their descriptors would see
the cut)."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from cwloc.cw.index import LocIndex
from cwloc.params import LocalizeParams
from cwloc.photo.passes import GROWTH
from cwloc.photo.read import Features, Photo
from cwloc.verify.guided import guided_matches, measure_chance, predict
from cwloc.verify.pose import PoseEstimate, refine_pose, reprojection_errors

CROP = 128  # px of the full photo, each side of a crop
MARGIN = 12  # px: features this near a crop's inner edge are dropped


@dataclass
class Refinement:
    """What the refinement did, for the result's JSON (``refinement``) and the panel."""

    octave: int = 0  # SIFT first octave in the crops (crop_octave)
    crops: int = 0
    crop_size: int = CROP
    features: int = 0  # full-resolution features in the crops
    predicted: int = 0  # model points the pose predicts inside the crops
    matches: int = 0  # of those, guided-matched
    inliers: int = 0  # the refined pose's inliers (0: the coarse pose kept)
    full_resolution_inliers: int = 0  # of those, guided matches in the crops
    seconds: float = 0.0
    cpu_seconds: float = 0.0

    def to_json(self) -> dict:
        out = dataclasses.asdict(self)
        return {k: round(v, 6) if isinstance(v, float) else v for k, v in out.items()}


def crop_windows(xy: np.ndarray, width: int, height: int, count: int) -> np.ndarray:
    """(k, 4) windows x0, y0, x1, y1, k ≤ ``count``: the photo split into about ``count``
    regions (a grid of its aspect); the cells of a ``CROP`` px grid holding points of ``xy``
    taken fullest first in each region, in turns over the regions (each region's fullest
    cell, then each one's second, ...), and a ``CROP`` px window centred on each cell's
    points."""
    if len(xy) == 0 or count < 1:
        return np.zeros((0, 4), np.int64)
    cols = max(1, round(math.sqrt(count * width / height)))
    rows = max(1, count // cols)
    cell = np.floor(xy / CROP).astype(np.int64)
    centre = (cell + 0.5) * CROP  # a cell's region: its centre's
    col = np.clip((centre[:, 0] * cols / width).astype(np.int64), 0, cols - 1)
    row = np.clip((centre[:, 1] * rows / height).astype(np.int64), 0, rows - 1)
    keys, inverse, counts = np.unique(np.c_[row * cols + col, cell], axis=0, return_inverse=True,
                                      return_counts=True)  # fmt: skip
    inverse = inverse.ravel()
    order = np.lexsort((-counts, keys[:, 0]))  # by region, its fullest cells first
    first = np.r_[True, np.diff(keys[order, 0]) != 0]
    rank = np.arange(len(order)) - np.maximum.accumulate(np.where(first, np.arange(len(order)), 0))
    top = order[np.lexsort((-counts[order], rank))[:count]]  # each region's fullest first
    mean = np.stack([np.bincount(inverse, xy[:, d], len(keys)) for d in (0, 1)], 1)
    centre = mean[top] / counts[top, None]
    size = np.minimum([CROP, CROP], [width, height])
    x0y0 = np.clip(np.round(centre - size / 2).astype(np.int64), 0, [width, height] - size)
    return np.c_[x0y0, x0y0 + size]


def crop_octave(long_side: int, image_size: int, first_octave: int) -> int:
    """The SIFT first octave of the crops: the coarsest (cheapest) that samples the photo at
    least ``GROWTH`` × as finely as the accepted pass (``image_size`` px, octave 0), and no
    finer than the last pass's ``first_octave``."""
    octave = math.floor(math.log2(long_side / (GROWTH * image_size)))
    return int(min(0, max(first_octave, octave)))


def crop_features(
    photo: Photo, windows: np.ndarray, octave: int, p: LocalizeParams, extract
) -> Features:  # fmt: skip
    """SIFT (``extract``: ``extract_gray`` or an extraction process's) at first octave
    ``octave`` on each window of the full photo, in the photo's pixels."""
    gray = photo.gray
    xy, desc = [np.zeros((0, 2))], [np.zeros((0, 128), np.uint8)]
    for x0, y0, x1, y1 in windows:
        f = extract(gray[y0:y1, x0:x1], p.max_features, octave, p.max_image_size, p.sift_device)
        inner = np.ones(len(f.xy), bool)
        for d, lo, hi, size in ((0, x0, x1, photo.width), (1, y0, y1, photo.height)):
            inner &= (f.xy[:, d] >= MARGIN) | (lo == 0)
            inner &= (f.xy[:, d] < hi - lo - MARGIN) | (hi == size)
        xy.append(f.xy[inner] + [x0, y0])
        desc.append(f.descriptors[inner])
    return Features(np.concatenate(xy), np.concatenate(desc))


def refine_at_full_resolution(
    index: LocIndex, photo: Photo, pose: PoseEstimate, image_size: int,
    inlier_points: np.ndarray, inlier_xy: np.ndarray, p: LocalizeParams, extract,
    cpu_time=time.process_time,
) -> tuple[PoseEstimate | None, np.ndarray, np.ndarray, Refinement]:  # fmt: skip
    """(refined pose, the model points of its inliers, their features' xy, what was done)
    for a pose accepted from a pass at ``image_size`` px with these inliers. It is refined
    on the guided matches in the crops and the inliers whose point they did not match again;
    None when it is kept as it was (too few of those within ``p.max_error``, or the refined
    pose has fewer inliers than the pose had). ``cpu_time``: the CPU clock of its record
    (``Localizer.cpu_time`` counts the extraction process's SIFT)."""
    start = time.perf_counter(), cpu_time()
    record = Refinement(octave=crop_octave(max(photo.width, photo.height), image_size,
                                           p.first_octave))  # fmt: skip
    count = int(p.refine_megapixels * 1e6 / (CROP * CROP * 4.0**-record.octave))
    windows = crop_windows(inlier_xy, photo.width, photo.height, count)
    feats = crop_features(photo, windows, record.octave, p, extract)
    record.crops, record.features = len(windows), len(feats.xy)
    everything = dataclasses.replace(p, verify_points=index.model.num_points)
    pred = predict(index, pose.cam_from_world, pose.intrinsics, everything)
    inside = np.zeros(len(pred.uv), bool)
    for x0, y0, x1, y1 in windows:
        inside |= (pred.uv >= [x0, y0]).all(1) & (pred.uv < [x1, y1]).all(1)
    pred = dataclasses.replace(pred, points=pred.points[inside], views=pred.views[inside],
                               uv=pred.uv[inside])  # fmt: skip
    record.predicted = len(pred.points)
    refined = None
    points, xy = np.zeros(0, np.int64), np.zeros((0, 2))
    if len(feats.xy) and len(pred.points):
        features = np.arange(len(feats.xy))
        measure_chance(index, pred, feats.descriptors, features, p)
        found = guided_matches(index, pred, feats.xy, feats.descriptors, features, p)
        points, xy = pred.points[found.found], feats.xy[found.feature[found.found]]
        record.matches = len(points)
        coarse = ~np.isin(inlier_points, points)  # the coarse inliers not matched again
        points, xy = np.r_[points, inlier_points[coarse]], np.r_[xy, inlier_xy[coarse]]
        xyz = index.model.xyz[points]
        mask = reprojection_errors(pose.cam_from_world, pose.intrinsics, xy, xyz) < p.max_error
        # refine_pose keeps the guess unless the refined pose has at least its inliers: here
        # the coarse pose's (its points, as matched now), not every match it starts from
        was = mask & np.isin(points, inlier_points)
        guess = PoseEstimate(pose.cam_from_world, pose.intrinsics, was, pose.focal_estimated)
        if mask.sum() >= p.min_inliers:
            refined = refine_pose(guess, xy, xyz, p)
        if refined is guess:
            refined = None
        if refined is not None:
            record.inliers = refined.num_inliers
            record.full_resolution_inliers = int(refined.inlier_mask[: record.matches].sum())
            points, xy = points[refined.inlier_mask], xy[refined.inlier_mask]
    record.seconds = time.perf_counter() - start[0]
    record.cpu_seconds = cpu_time() - start[1]
    return refined, points, xy, record
