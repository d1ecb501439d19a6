"""Robust fitting (Díaz & Fowlkes Alg. 4): P3P LO-RANSAC with a known focal length, or
P4Pf RANSAC estimating it, then non-linear refinement (pycolmap / COLMAP)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap

from cwloc.model.camera import MAX_FOCAL_FACTOR, MIN_FOCAL_FACTOR, Intrinsics
from cwloc.params import LocalizeParams

MIN_INLIER_RATIO = 0.01  # the inlier ratio RANSAC's trial count is bounded for by default


@dataclass
class PoseEstimate:
    cam_from_world: np.ndarray  # (3, 4)
    intrinsics: Intrinsics
    inlier_mask: np.ndarray  # (n,) bool
    focal_estimated: bool

    @property
    def num_inliers(self) -> int:
        return int(self.inlier_mask.sum())


def default_intrinsics(width: int, height: int) -> Intrinsics:
    """The starting guess COLMAP uses without EXIF: f = 1.2 · max(w, h), centred."""
    return Intrinsics(
        "SIMPLE_PINHOLE", width, height, (1.2 * max(width, height), width / 2, height / 2)
    )


def estimate_pose(
    xy: np.ndarray,
    xyz: np.ndarray,
    intrinsics: Intrinsics,
    estimate_focal: bool,
    p: LocalizeParams,
    min_inlier_ratio: float = MIN_INLIER_RATIO,
) -> PoseEstimate | None:
    """None when RANSAC finds no model or the focal is outside the sane range. RANSAC at
    ``p.max_error`` px, seeded by ``p.seed``, its trials bounded by those that find a model
    of ``min_inlier_ratio`` at its confidence; ``p.pose_solver``: ``p3p`` (P3P / P4Pf
    LO-RANSAC) or ``dlt6`` (:func:`estimate_pose_dlt6`)."""
    if p.pose_solver == "dlt6":
        return estimate_pose_dlt6(xy, xyz, intrinsics, estimate_focal, p.max_error, p.seed)
    max_error, seed = p.max_error, p.seed
    if len(xy) < 4:
        return None
    camera = intrinsics.to_pycolmap()  # the estimator mutates its camera: a fresh copy
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.estimate_focal_length = estimate_focal
    est.ransac.max_error = max_error
    est.ransac.min_inlier_ratio = min_inlier_ratio
    est.ransac.random_seed = seed
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = estimate_focal
    ans = pycolmap.estimate_and_refine_absolute_pose(
        np.asarray(xy, np.float64), np.asarray(xyz, np.float64), camera, est, ref
    )
    if ans is None:
        return None
    size = max(intrinsics.width, intrinsics.height)
    if not MIN_FOCAL_FACTOR * size <= camera.mean_focal_length() <= MAX_FOCAL_FACTOR * size:
        return None
    return PoseEstimate(
        cam_from_world=ans["cam_from_world"].matrix(),
        intrinsics=Intrinsics.from_pycolmap(camera),
        inlier_mask=np.asarray(ans["inlier_mask"], dtype=bool),
        focal_estimated=estimate_focal,
    )


def estimate_pose_dlt6(
    xy: np.ndarray,
    xyz: np.ndarray,
    intrinsics: Intrinsics,
    estimate_focal: bool,
    max_error: float,
    seed: int = 0,
    max_trials: int = 10000,
    confidence: float = 0.99999,
) -> PoseEstimate | None:
    """The pose step of Li, Snavely & Huttenlocher (ECCV 2010): the 6-point DLT in RANSAC
    (hypotheses vectorized in numpy), the DLT again on the inliers, then pycolmap's
    non-linear refinement. A known focal: the DLT runs on undistorted normalized image
    coordinates and R is the rotation nearest P's left 3×3. Estimating it (zero skew,
    square pixels, principal point kept): on centred pixel coordinates, and the focal is
    the ratio of the norms of that 3×3's first two rows to its third."""
    if len(xy) < 6:
        return None
    xy, xyz = np.asarray(xy, np.float64), np.asarray(xyz, np.float64)
    camera = intrinsics.to_pycolmap()
    if estimate_focal:
        scale = float(max(intrinsics.width, intrinsics.height))
        u = (xy - [camera.principal_point_x, camera.principal_point_y]) / scale
    else:
        scale = float(camera.mean_focal_length())
        u = np.asarray(camera.cam_from_img(xy), np.float64)
    thr = max_error / scale
    mu = xyz.mean(0)
    s3 = np.sqrt(3) / max(np.linalg.norm(xyz - mu, axis=1).mean(), 1e-12)
    xh = np.hstack([(xyz - mu) * s3, np.ones((len(xyz), 1))])  # normalized homogeneous 3D

    def dlt(idx: np.ndarray) -> np.ndarray:  # (T, k) samples → (T, 3, 4) projections
        x, uu = xh[idx], u[idx]
        a = np.zeros((*idx.shape[:1], 2 * idx.shape[1], 12))
        a[:, 0::2, 0:4], a[:, 0::2, 8:12] = x, -uu[..., :1] * x
        a[:, 1::2, 4:8], a[:, 1::2, 8:12] = x, -uu[..., 1:] * x
        return np.linalg.svd(a)[2][:, -1].reshape(-1, 3, 4)

    def inliers(proj: np.ndarray) -> np.ndarray:  # (T, 3, 4) → (T, n) inlier masks
        p = np.einsum("tij,nj->tni", proj, xh)
        front = p[..., 2] * np.linalg.det(proj[:, :, :3])[:, None] > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            err = np.linalg.norm(p[..., :2] / p[..., 2:] - u, axis=2)
        return front & (err < thr)

    rng = np.random.default_rng(seed)
    best = np.zeros(len(xy), dtype=bool)
    trials, needed = 0, max_trials
    while trials < min(needed, max_trials):
        idx = rng.random((500, len(xy))).argpartition(6, axis=1)[:, :6]
        mask = inliers(dlt(idx))
        counts = mask.sum(1)
        if counts.max() > best.sum():
            best = mask[counts.argmax()]
        trials += len(idx)
        w = best.mean()
        if w > 0:
            needed = np.log(1 - confidence) / np.log(max(1 - w**6, 1e-300))
    for _ in range(3):  # local optimization: the DLT on all inliers
        if best.sum() < 6:
            return None
        refit = inliers(dlt(np.flatnonzero(best)[None]))[0]
        if refit.sum() < best.sum():
            break
        best = refit
    proj = dlt(np.flatnonzero(best)[None])[0]
    proj = proj @ np.block([[s3 * np.eye(3), -s3 * mu[:, None]], [np.zeros((1, 3)), 1]])
    proj *= np.sign(np.linalg.det(proj[:, :3]))
    rows = np.linalg.norm(proj[:, :3], axis=1)
    a = (rows[0] + rows[1]) / (2 * rows[2]) if estimate_focal else 1.0
    proj = np.diag([1 / a, 1 / a, 1.0]) @ proj / rows[2]
    uu, _, vt = np.linalg.svd(proj[:, :3])
    rotation = uu @ vt
    translation = proj[:, 3] / np.linalg.svd(proj[:, :3])[1].mean()
    if estimate_focal:
        focal = a * scale
        size = max(intrinsics.width, intrinsics.height)
        if not MIN_FOCAL_FACTOR * size <= focal <= MAX_FOCAL_FACTOR * size:
            return None
        params = np.asarray(camera.params, np.float64)
        params[list(camera.focal_length_idxs())] = focal
        camera.params = params
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = estimate_focal
    start = pycolmap.Rigid3d(np.hstack([rotation, translation[:, None]]))
    ans = pycolmap.refine_absolute_pose(start, xy, xyz, best[:, None], camera, ref)
    if ans is None:
        return None
    pose = ans["cam_from_world"].matrix()
    refined = Intrinsics.from_pycolmap(camera)
    mask = reprojection_errors(pose, refined, xy, xyz) < max_error
    return PoseEstimate(pose, refined, mask, estimate_focal)


def refine_pose(
    pose: PoseEstimate, xy: np.ndarray, xyz: np.ndarray, p: LocalizeParams
) -> PoseEstimate:  # fmt: skip
    """``pose`` refined (pycolmap's non-linear refinement, the focal too when it was
    estimated) on the matches within ``p.max_error`` px of it, then re-gated; twice. The
    inlier mask is over ``xy``. Unchanged when fewer than ``p.min_inliers`` are within."""
    xy, xyz = np.asarray(xy, np.float64), np.asarray(xyz, np.float64)
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = pose.focal_estimated
    cam_from_world, intrinsics = pose.cam_from_world, pose.intrinsics
    mask = reprojection_errors(cam_from_world, intrinsics, xy, xyz) < p.max_error
    for _ in range(2):
        if mask.sum() < p.min_inliers:
            return pose
        camera = intrinsics.to_pycolmap()  # mutated when the focal is refined
        start = pycolmap.Rigid3d(cam_from_world)
        ans = pycolmap.refine_absolute_pose(start, xy, xyz, mask[:, None], camera, ref)
        if ans is None:
            return pose
        cam_from_world, intrinsics = (
            ans["cam_from_world"].matrix(),
            Intrinsics.from_pycolmap(camera),
        )
        mask = reprojection_errors(cam_from_world, intrinsics, xy, xyz) < p.max_error
    if mask.sum() < pose.num_inliers:
        return pose
    return PoseEstimate(cam_from_world, intrinsics, mask, pose.focal_estimated)


def reprojection_errors(
    cam_from_world: np.ndarray, intrinsics: Intrinsics, xy: np.ndarray, xyz: np.ndarray
) -> np.ndarray:
    """Pixel distance between ``xy`` and the projection of ``xyz`` (inf behind the camera)."""
    cam = xyz @ cam_from_world[:, :3].T + cam_from_world[:, 3]
    proj = np.asarray(intrinsics.to_pycolmap().img_from_cam(cam), dtype=np.float64)
    err = np.linalg.norm(proj - xy, axis=1)
    err[cam[:, 2] <= 0] = np.inf
    return err
