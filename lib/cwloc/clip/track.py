"""A frame localized from the previous one's pose: the points that pose (moved on at the
clip's last velocity) predicts visible are matched to the frame's features near their
predicted projections (``verify.guided``; again in a wider radius when too few hold: a turn
that speeds up or slows down), the pose is fitted to those matches
(``verify.pose``) and confirmed three ways, else the frame is localized cold:

- *inliers*: at least ``min_inliers``;
- *speed*: the camera moved at most ``max_speed`` × the time since the previous pose and
  turned at most ``max_turn`` × that time;
- *place check*: the view the fitted pose predicts, on points the fit did not use, is found
  beyond chance (Lowe's binomial bound at α / 2, either kind of structure). At a reused
  facade the prior keeps the frame at its own place: the guided matches are to the points
  of that place only, so the pose cannot slide to a twin (which the speed bound would
  also refuse)."""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from cwloc.cw.index import LocIndex
from cwloc.model.camera import Intrinsics, projection_center
from cwloc.params import ClipParams, LocalizeParams
from cwloc.photo.read import Features
from cwloc.results import LocalizationResult
from cwloc.verify.guided import evidence, guided_matches, measure_chance, predict
from cwloc.verify.pose import PoseEstimate, estimate_pose, refine_pose, reprojection_errors
from cwloc.verify.sanity import implausible_pose

from .smooth import angle_deg, exp_so3, log_so3


def extrapolate(prev: np.ndarray, before: np.ndarray | None, dt: float, dt_before: float):
    """The pose ``dt`` after ``prev`` at the constant velocity from ``before`` to ``prev``
    (``dt_before`` apart; both negative backwards in time); ``prev`` without ``before``."""
    if before is None or dt_before == 0:
        return prev
    ratio = dt / dt_before
    turn = exp_so3(log_so3(prev[:, :3] @ before[:, :3].T) * ratio)
    rot = turn @ prev[:, :3]
    c_prev, c_before = projection_center(prev), projection_center(before)
    centre = c_prev + (c_prev - c_before) * ratio
    return np.hstack([rot, (-rot @ centre)[:, None]])


def track_frame(
    index: LocIndex, feats: Features, name: str, prior: np.ndarray, previous: np.ndarray,
    dt: float, camera: Intrinsics, estimate_focal: bool, p: LocalizeParams, cp: ClipParams,
) -> LocalizationResult:  # fmt: skip
    """The frame's pose from the ``prior`` (the predicted pose; ``previous``: the last
    frame's, ``dt`` seconds before), or ``not_localized`` with the reason it is not
    confirmed (module docstring). The pose is fitted to the guided matches (within
    ``track_radius`` of the prior's projections, then ``track_wide_radius`` if they give
    too few inliers) of a random half of the predicted points;
    the place check is made at that pose on the other half (``verify_radius``), points
    the fit never saw; the pose is then refined on both halves' matches."""
    result = LocalizationResult(name, "not_localized", method="track", params=p.to_dict())
    t = time.perf_counter()
    everything = np.arange(len(feats.xy))
    desc = feats.descriptors
    pred = predict(index, prior, camera, p)
    result.counts.update(features=len(feats.xy), predicted=len(pred.points))
    if len(pred.points) < 2 * p.min_inliers or len(everything) < p.min_inliers:
        result.reason = f"the prior predicts {len(pred.points)} points, {len(everything)} features"
        return _timed(result, t)
    held_out = np.random.default_rng(p.seed).random(len(pred.points)) < 0.5
    measure_chance(index, pred, desc, everything, p)
    wide = [cp.track_wide_radius] if cp.track_wide_radius > cp.track_radius else []
    for radius in [cp.track_radius, *wide]:
        found = guided_matches(index, pred, feats.xy, desc, everything,
                               replace(p, verify_radius=radius))  # fmt: skip
        fit = found.found & ~held_out
        xy, xyz = feats.xy[found.feature[fit]], index.model.xyz[pred.points[fit]]
        pose = estimate_pose(xy, xyz, camera, estimate_focal, p)
        result.counts.update(guided_matches=int(fit.sum()), radius=radius)
        result.reason = _unconfirmed(pose, len(xy), previous, dt, p, cp)
        if not result.reason:
            break
    if result.reason:
        return _timed(result, t)
    cfw = pose.cam_from_world
    check = predict(index, cfw, pose.intrinsics, p)
    keep = ~np.isin(check.points, pred.points[~held_out])
    check.points, check.views, check.uv = check.points[keep], check.views[keep], check.uv[keep]
    measure_chance(index, check, desc, everything, p)
    near = guided_matches(index, check, feats.xy, desc, everything, p)
    ev = evidence(index, check, near, np.zeros(0, np.int64), np.zeros(0, np.int64))
    level = math.log10(p.verify_alpha / 2)
    result.margin = level - min(ev.unique.log10_p, ev.repeated.log10_p)
    result.candidates = [{"unique": ev.unique.to_json(), "repeated": ev.repeated.to_json()}]
    if result.margin < 0:
        result.reason = "the view the pose predicts is not found beyond chance (place check)"
        return _timed(result, t)
    feature = np.r_[found.feature[fit], near.feature[near.found]]
    point = np.r_[pred.points[fit], check.points[near.found]]
    xy, xyz = feats.xy[feature], index.model.xyz[point]
    pose = refine_pose(PoseEstimate(cfw, pose.intrinsics, np.ones(len(xy), bool),
                                    pose.focal_estimated), xy, xyz, p)  # fmt: skip
    cfw = pose.cam_from_world  # its inliers: within max_error (also when not refined)
    inl = reprojection_errors(cfw, pose.intrinsics, xy, xyz) < p.max_error
    problem = implausible_pose(index, cfw, point[inl], xy[inl], p.min_inliers)
    if problem:
        result.reason = problem
        return _timed(result, t)
    result.status = "localized"
    result.cam_from_world, result.intrinsics = cfw, pose.intrinsics
    result.num_inliers = int(inl.sum())
    result.inlier_xy, result.inlier_xyz = xy[inl], xyz[inl]
    result.inlier_point_ids = index.model.point_ids[point[inl]]
    err = reprojection_errors(cfw, pose.intrinsics, xy[inl], xyz[inl])
    result.mean_reprojection_error = float(err.mean())
    return _timed(result, t)


def _unconfirmed(pose: PoseEstimate | None, matches: int, previous: np.ndarray, dt: float,
                 p: LocalizeParams, cp: ClipParams) -> str:  # fmt: skip
    """Why the fitted pose is not confirmed by its inliers and the speed bound, or ""."""
    if pose is None or pose.num_inliers < p.min_inliers:
        got = 0 if pose is None else pose.num_inliers
        return f"{got} inliers of {matches} guided matches (need {p.min_inliers})"
    cfw = pose.cam_from_world
    moved = float(np.linalg.norm(projection_center(cfw) - projection_center(previous)))
    turned = float(angle_deg(cfw[:, :3], previous[:, :3]))
    if moved > cp.max_speed * dt or turned > cp.max_turn * dt:
        return (f"moved {moved:.3g} and turned {turned:.1f}° in {dt:.3g} s (at most "
                f"{cp.max_speed:g}/s and {cp.max_turn:g}°/s)")  # fmt: skip
    return ""


def _timed(result: LocalizationResult, start: float) -> LocalizationResult:
    result.timings["tracking"] = time.perf_counter() - start
    return result
