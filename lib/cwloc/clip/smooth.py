"""Robust smoothing of a clip's camera path: locally weighted regression with robustness
iterations (Cleveland, JASA 1979, Sec. 2: tricube weights over the r nearest frames in time,
bisquare robustness weights from the residuals, B(e / 6s) with s their median), with a
local quadratic (Cleveland & Devlin, JASA 1988) so that a steady turn or acceleration is
followed rather than blurred. Centres are fitted in the world frame, rotations in the tangent
space at each frame (the rotation vectors of R_j R_iᵀ). A frame without a pose between posed
ones gets the fit at its time (interpolated, by a local cubic); none is extrapolated past
the first or last."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEGREE = 2  # local polynomial degree (Cleveland & Devlin's quadratic loess)
# a frame without its own pose (a gap) is fitted by the local cubic: no own measurement to
# average, and the quadratic cuts across the inflection of a turn that speeds up and slows
# down (chosen between 2 and 3 on the clips of seeds 0-2: seed 0's turn, in its gap, 5.3° ->
# 1.3°; a cubic at every frame smooths less: jitter up to 1.5x the truth's, from 1.1x)
GAP_DEGREE = 3
ROBUSTNESS_ITERATIONS = 2  # Cleveland's t = 2
OUTLIER = 6.0  # bisquare weights vanish beyond 6 × the median residual (Cleveland, Sec. 2)
# a frame's fit uses the posed frames turned less than this from its tangent space's frame:
# their rotation vectors stay clear of π, where the logarithm wraps (a fast turn's window;
# chosen among 90, 120 and 150 on the clips of seeds 0-2)
MAX_TANGENT_DEG = 150.0


def exp_so3(r: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors → (..., 3, 3) rotation matrices (Rodrigues)."""
    r = np.asarray(r, np.float64)
    theta = np.linalg.norm(r, axis=-1)[..., None, None]
    k = np.zeros((*r.shape[:-1], 3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -r[..., 2], r[..., 1], -r[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    small = theta < 1e-8
    a = np.where(small, 1.0, np.sin(theta) / np.where(small, 1.0, theta))
    b = np.where(small, 0.5, (1 - np.cos(theta)) / np.where(small, 1.0, theta) ** 2)
    return np.eye(3) + a * k + b * (k @ k)


def log_so3(rot: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices → (..., 3) rotation vectors (angles below π)."""
    rot = np.asarray(rot, np.float64)
    cos = np.clip((np.trace(rot, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    theta = np.arccos(cos)
    v = np.stack([rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0],
                  rot[..., 1, 0] - rot[..., 0, 1]], -1)  # fmt: skip
    sin = np.sin(theta)
    scale = np.where(sin > 1e-8, theta / (2 * np.where(sin > 1e-8, sin, 1.0)), 0.5)
    return v * scale[..., None]


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between rotations ``a`` and ``b`` (..., 3, 3)."""
    cos = (np.trace(a @ np.swapaxes(b, -1, -2), axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


@dataclass
class Smoothed:
    """Per frame of the clip: the smoothed camera (R world-to-camera, centre), whether it is
    fitted (False: before the first or after the last posed frame), and whether the frame's
    own pose was rejected as an outlier (robustness weight 0)."""

    rotation: np.ndarray  # (N, 3, 3)
    center: np.ndarray  # (N, 3)
    fitted: np.ndarray  # (N,) bool
    outlier: np.ndarray  # (N,) bool


def smooth_path(
    times: np.ndarray, rotation: np.ndarray, center: np.ndarray, posed: np.ndarray, window: int
) -> Smoothed:  # fmt: skip
    """The robust local-quadratic fit at every frame's time, of the posed frames'
    rotations and centres: each frame's r = 2·``window`` + 1 nearest posed frames in time
    (``window`` 0: the poses as they are, gaps interpolated from the two nearest)."""
    times = np.asarray(times, np.float64)
    n = len(times)
    idx = np.flatnonzero(posed)
    out_r, out_c = np.repeat(np.eye(3)[None], n, 0), np.zeros((n, 3))
    fitted = np.zeros(n, bool)
    outlier = np.zeros(n, bool)
    if len(idx) == 0:
        return Smoothed(out_r, out_c, fitted, outlier)
    inside = (times >= times[idx[0]]) & (times <= times[idx[-1]])
    r = max(2 * window + 1, 2)
    robust = np.ones((2, len(idx)))  # the centres' and the rotations' robustness weights
    for iteration in range(ROBUSTNESS_ITERATIONS + 1 if window else 1):
        last = iteration == ROBUSTNESS_ITERATIONS or not window
        targets = np.flatnonzero(inside) if last else idx
        fit_r, fit_c = _fit(times, rotation, center, idx, robust, targets, r)
        if last:
            out_r[targets], out_c[targets] = fit_r, fit_c
            fitted[targets] = True
            break
        robust[0] = _bisquare(np.linalg.norm(fit_c - center[idx], axis=1))
        robust[1] = _bisquare(np.radians(angle_deg(fit_r, rotation[idx])))
    outlier[idx[robust[0] == 0]] = True
    return Smoothed(out_r, out_c, fitted, outlier)


def _bisquare(e: np.ndarray) -> np.ndarray:
    s = np.median(e)
    if s <= 0:
        return np.ones_like(e)
    u = e / (OUTLIER * s)
    return np.where(u < 1, (1 - u**2) ** 2, 0.0)


def _fit(times, rotation, center, idx, robust, targets, r):
    """The weighted local fit at the times of ``targets`` from the posed frames ``idx``
    (centres and rotations each with their own robustness weights, ``robust`` (2, n));
    a target without its own pose among them is fitted by the local cubic."""
    t = times[idx]
    fit_r, fit_c = np.zeros((len(targets), 3, 3)), np.zeros((len(targets), 3))
    use = robust.max(0) > 0
    for k, i in enumerate(targets):
        dist = np.abs(t - times[i])
        nearest = int(np.argmin(np.where(use, dist, np.inf))) if use.any() else int(np.argmin(dist))
        base = idx[nearest]  # the nearest posed frame: the tangent space
        ok = use & (angle_deg(rotation[idx], rotation[base]) < MAX_TANGENT_DEG)
        ok[nearest] = True
        order = np.argsort(np.where(ok, dist, np.inf), kind="stable")[: min(r, int(ok.sum()))]
        d = dist[order]
        h = max(d.max() * 1.0001, 1e-9)
        tricube = (1 - (d / h) ** 3) ** 3
        x = t[order] - times[i]
        local = log_so3(rotation[idx[order]] @ rotation[base].T)
        top = DEGREE if (idx[order] == i).any() else GAP_DEGREE
        fit_c[k] = _local_fit(x, center[idx[order]], tricube * robust[0, order], center[base], top)
        fit_r[k] = (
            exp_so3(_local_fit(x, local, tricube * robust[1, order], 0, top)) @ rotation[base]
        )
    return fit_r, fit_c


def _local_fit(x: np.ndarray, y: np.ndarray, w: np.ndarray, fallback, top: int) -> np.ndarray:
    """The weighted local polynomial (degree ≤ ``top``) of ``y`` over ``x`` at x = 0;
    ``fallback`` without two weighted points."""
    degree = min(top, len(x) - 1, int((w > 0).sum()) - 1)
    if degree < 1 or w.sum() <= 0:
        return np.broadcast_to(fallback, y.shape[1:]).astype(np.float64)
    design = np.vander(x, degree + 1, increasing=True) * np.sqrt(w)[:, None]
    return np.linalg.lstsq(design, y * np.sqrt(w)[:, None], rcond=None)[0][0]
