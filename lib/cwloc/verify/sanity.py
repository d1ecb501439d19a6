"""Last checks of a pose before it is reported. A photo of an unrelated place, or a mirrored
photo of this one, can reach the inlier count: repeated or symmetric textures match, one
keypoint found with two orientations (or one point matched twice) counts twice, and a
mirrored view of a facade is explained by a camera standing behind it. Such a camera sees
its inliers from the side no model camera saw them from, or stands far outside the model."""

from __future__ import annotations

import numpy as np

from cwloc.model.camera import projection_center
from cwloc.nn import gather

MAX_DISTANCE_FACTOR = 2.0  # × the model's diagonal: how far outside the model a camera may be
MAX_VIEW_ANGLE = 90.0  # degrees between the photo's ray to a point and the nearest model ray
MIN_SEEN_SHARE = 0.5  # share of inliers that must be seen from a model camera's side
_MAX_SAMPLE = 100_000  # points sampled for the model's bounds


def model_bounds(xyz: np.ndarray, centers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Robust box of the model: 1–99 % of its points (sampled), grown to hold its cameras."""
    step = max(1, len(xyz) // _MAX_SAMPLE)
    lo, hi = np.percentile(xyz[::step], [1, 99], axis=0)
    return np.minimum(lo, centers.min(0)), np.maximum(hi, centers.max(0))


def implausible_pose(
    index, cam_from_world: np.ndarray, points: np.ndarray, xy: np.ndarray, min_inliers: int
) -> str | None:
    """Why the pose, with inliers at model ``points`` (indices) seen at photo pixels ``xy``,
    cannot be a photo of the model; None when it can."""
    model = index.model
    xyz = model.xyz[points]
    if not np.isfinite(cam_from_world).all():
        return "the estimated pose is not finite"
    distinct = distinct_inliers(points, xy)
    if distinct < min_inliers:  # a keypoint with two orientations is one constraint, not two
        return f"{distinct} distinct inliers of {len(points)} (need {min_inliers})"
    depth = xyz @ cam_from_world[2, :3] + cam_from_world[2, 3]
    if (depth <= 0).any():
        return f"{int((depth <= 0).sum())} inliers lie behind the estimated camera"
    centre = projection_center(cam_from_world)
    lo, hi = index.bounds
    diagonal = float(np.linalg.norm(hi - lo))
    outside = float(np.linalg.norm(centre - np.clip(centre, lo, hi)))
    if outside > MAX_DISTANCE_FACTOR * diagonal:
        return (
            f"the estimated camera stands {outside:.3g} units outside the model "
            f"(size {diagonal:.3g}): not a photo of this place"
        )
    seen = seen_share(index, centre, points)
    if seen < MIN_SEEN_SHARE:
        return (
            f"the estimated camera sees {100 * (1 - seen):.0f} % of its inliers from behind "
            "(a mirrored photo, or another place)"
        )
    return None


def distinct_inliers(points: np.ndarray, xy: np.ndarray) -> int:
    """Inliers that are distinct both as model points and as photo pixels."""
    pixels = np.unique(np.round(np.asarray(xy)).astype(np.int64), axis=0)
    return min(len(np.unique(points)), len(pixels))


def seen_share(index, centre: np.ndarray, points: np.ndarray) -> float:
    """Share of ``points`` whose ray to ``centre`` is within MAX_VIEW_ANGLE of the ray to a
    model camera observing the point."""
    if len(points) == 0:
        return 0.0
    images, owner = gather(index.point_images, index.point_image_start, points)
    xyz = index.model.xyz[points]
    to_photo = _unit(centre - xyz)
    to_model = _unit(index.model.centers()[images] - xyz[owner])
    cos = np.einsum("ij,ij->i", to_photo[owner], to_model)
    best = np.full(len(points), -1.0)
    np.maximum.at(best, owner, cos)
    return float((best > np.cos(np.radians(MAX_VIEW_ANGLE))).mean())


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
