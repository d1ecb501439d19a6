"""A whole clip into one camera path: the first frame and every frame after a loss localized
cold (the method with its place check), the others tracked from the previous pose
(``track``), and the frames before the first localized one tracked backwards from it; one
set of intrinsics for the clip (given, a movie's metadata, EXIF of a sequence's frames, or
the median of the per-frame P4Pf focals with every frame re-solved at it), or each frame's
own focal when it changes (EXIF focals that differ, or ``ClipParams.zoom``); then the
robust smoother (``smooth``). Frames still ambiguous, in runs between the same places, are
decided by their evidence pooled over the run (``pool``), then the frames after and before a
decided run by the clip's continuity (``_continue``). Each frame's first result (cold or
tracked) is appended to a results stream as it is done, so an interrupted clip resumes where
it stopped; the passes over the whole clip (backwards, pooled, the decided runs'
neighbours) are redone from those results, so a resumed clip's place decisions and poses are
those of one run through."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from cwloc.localizer import Localizer
from cwloc.model.camera import Intrinsics, format_pose_line, projection_center, rotmat_to_qvec
from cwloc.params import ClipParams, LocalizeParams
from cwloc.photo.read import Photo, sift_device
from cwloc.progress import CancelToken, ProgressFn, check, report
from cwloc.results import LocalizationResult, ResultStream
from cwloc.verify.pose import estimate_pose, reprojection_errors

from . import pool
from .read import Clip, Frame
from .smooth import angle_deg, exp_so3, smooth_path
from .track import extrapolate, track_frame

log = logging.getLogger(__name__)

STATUSES = ("localized", "interpolated", "lost")
TRACK_MIN_SIZE = 480  # px: tracked frames are not scaled below this (long side): fewer features


@dataclass
class FrameResult:
    """One frame: its raw result (tracked or cold), its final status and camera."""

    frame: Frame
    raw: LocalizationResult
    status: str = "lost"  # localized | interpolated | lost
    cam_from_world: np.ndarray | None = None  # smoothed / interpolated
    intrinsics: Intrinsics | None = None  # the clip's, or the frame's own when the focal changes
    outlier: bool = False  # its own pose rejected by the smoother
    reprojection_before: float = float("nan")  # mean px on its inliers, own pose
    reprojection_after: float = float("nan")  # the same at the final pose

    @property
    def tracked(self) -> bool:
        return self.raw.method == "track"

    def to_json(self) -> dict:
        r = self.raw
        out = {
            "name": self.frame.name, "index": self.frame.index, "time": self.frame.time,
            "file": self.frame.file, "status": self.status, "outlier": self.outlier,
            "source": "track" if self.tracked else "cold", "raw_status": r.status,
            "reason": r.reason, "num_inliers": r.num_inliers,
            "reprojection_before": _num(self.reprojection_before),
            "reprojection_after": _num(self.reprojection_after),
            "timings": {k: round(v, 6) for k, v in r.timings.items()},
        }  # fmt: skip
        if r.cam_from_world is not None:
            out["raw"] = _pose_json(r.cam_from_world)
        if self.cam_from_world is not None:
            out.update(_pose_json(self.cam_from_world))
        if self.intrinsics is not None:
            out["intrinsics"] = self.intrinsics.to_dict()
        return out


@dataclass
class ClipResult:
    clip: Clip
    frames: list[FrameResult]
    intrinsics: Intrinsics | None  # the clip's one camera; None when the focal changes
    focal_source: str
    place_decisions: list[dict] = field(default_factory=list)  # ``pool.RunDecision``s

    def counts(self) -> dict[str, int]:
        out = {s: sum(f.status == s for f in self.frames) for s in STATUSES}
        out["tracked"] = sum(f.tracked and f.raw.localized for f in self.frames)
        out["cold"] = sum(not f.tracked for f in self.frames)
        return out

    def pose_lines(self) -> list[str]:
        """hloc's ``name qw qx qy qz tx ty tz`` of every localized or interpolated frame."""
        return [format_pose_line(f.frame.name, f.cam_from_world) for f in self.frames
                if f.cam_from_world is not None]  # fmt: skip

    def to_json(self) -> dict:
        c = self.clip
        return {
            "clip": {"path": str(c.path), "kind": c.kind, "fps": c.fps, "width": c.width,
                     "height": c.height, "frames_in_clip": c.count,
                     "params": c.params.to_dict()},
            "intrinsics": self.intrinsics.to_dict() if self.intrinsics else None,
            "focal_source": self.focal_source,
            "counts": self.counts(),
            "place_decisions": self.place_decisions,
            "frames": [f.to_json() for f in self.frames],
        }  # fmt: skip


def localize_clip(
    loc: Localizer, clip: Clip, params: LocalizeParams = LocalizeParams(),
    intrinsics: Intrinsics | None = None, stream: ResultStream | None = None,
    progress: ProgressFn | None = None, cancel: CancelToken | None = None,
    on_frame: Callable[[int, int, Frame, LocalizationResult], None] | None = None,
) -> ClipResult:  # fmt: skip
    """Every frame of ``clip`` (module docstring); ``stream``'s frames already done are
    reused, ``on_frame(i, n, frame, raw)`` sees each frame as it is done."""
    cp = clip.params
    done = _done(loc, stream)
    total = len(clip.indices)
    frames: list[FrameResult] = []
    given = "given"
    if intrinsics is None and clip.intrinsics is not None and params.focal_mode != "estimate":
        intrinsics, given = clip.intrinsics, "metadata"
    camera = (intrinsics, given)  # the tracked frames' camera and its focal's source
    last: list[tuple[float, np.ndarray]] = []  # (time, pose) of the last two posed frames
    for i, (frame, gray) in enumerate(clip.frames(skip={int(n[6:]) for n in done})):
        check(cancel)
        report(progress, f"frame {i + 1}/{total}", i / total)
        if gray is None:
            raw = done[frame.name]
        else:
            photo = Photo(Path(frame.file or frame.name), clip.width, clip.height, gray)
            raw = _localize_frame(loc, photo, frame, last, camera, params, cp, cancel)
            raw.photo = frame.name
            if stream is not None:
                stream.append(raw)
        if raw.localized:
            last = [*last[-1:], (frame.time, raw.cam_from_world)]
            if intrinsics is None:
                camera = (raw.intrinsics, raw.focal_source)
        frames.append(FrameResult(frame, raw))
        if on_frame is not None:
            on_frame(i, total, frame, raw)
    # The passes over the whole clip start from the frames' first results (the stream's):
    # a resumed clip redoes them, its place decisions and poses those of one run through.
    report(progress, "tracking backwards", 1.0)
    fresh = np.array([f.raw.localized for f in frames], bool)
    _continue(loc, clip, frames, fresh, -1, intrinsics, params, cp, cancel)
    report(progress, "pooling the ambiguous frames' evidence", 1.0)
    fresh[:] = False
    decisions = _pool_runs(loc, clip, frames, fresh, intrinsics, params, cp, cancel)
    if fresh.any():
        _continue(loc, clip, frames, fresh, 1, intrinsics, params, cp, cancel)
        _continue(loc, clip, frames, fresh, -1, intrinsics, params, cp, cancel)
    report(progress, "smoothing", 1.0)
    fixed, source = (intrinsics, given) if intrinsics else _clip_intrinsics(frames, params, cp)
    _finish(frames, fixed, cp, params)
    return ClipResult(clip, frames, fixed, source, decisions)


def _localize_frame(loc, photo, frame, last, camera, params, cp, cancel):
    """Tracked from the last pose when there is one and it is confirmed, else cold."""
    t, cpu = time.perf_counter(), time.process_time()
    raw, why = None, ""
    if last and camera[0] is not None:
        raw = _track(loc, photo, frame, last[-1], last[0] if len(last) == 2 else None, camera,
                     params, cp)  # fmt: skip
        if not raw.localized:
            why = raw.reason
            log.info("%s: not tracked (%s); localizing it cold", frame.name, why)
            raw = None
    if raw is None:
        given = None if camera[1] == "estimated" else camera[0]
        raw = loc.localize(photo, params, given, cancel=cancel)
        if raw.status == "ambiguous" and last:
            _keep_place(raw, last[-1], frame.time, cp)
        if why:
            raw.reason = f"not tracked: {why}" + (f"; {raw.reason}" if raw.reason else "")
    raw.timings["total"] = time.perf_counter() - t
    raw.timings["cpu"] = time.process_time() - cpu
    return raw


def _track(loc, photo, frame, prev, before, camera, params, cp) -> LocalizationResult:
    """The frame tracked from the posed frame ``prev`` (time, pose), moved on at the
    velocity from ``before`` (or None) to it; forwards or backwards in time."""
    camera, source = camera
    feats, sift = _track_features(loc, photo, params, cp)
    prev_t, prev_pose = prev
    before_t, before_pose = before if before is not None else (prev_t, None)
    dt = frame.time - prev_t
    prior = extrapolate(prev_pose, before_pose, dt, prev_t - before_t)
    raw = track_frame(loc.index, feats, frame.name, prior, prev_pose, max(abs(dt), 1e-6),
                      camera, source == "estimated", params, cp)  # fmt: skip
    raw.timings["features"] = sift
    raw.focal_source = source
    return raw


def _track_features(loc, photo, params, cp):
    """(the features of a tracked frame, the seconds their SIFT took): SIFT on the frame
    scaled by ``track_scale`` (not below ``TRACK_MIN_SIZE``), back in the frame's pixels."""
    sift = time.perf_counter()
    device = sift_device(params.sift_device, params.max_features, cp.track_first_octave)
    gray = photo.gray
    size = max(gray.shape)
    scale = max(cp.track_scale, min(1.0, TRACK_MIN_SIZE / size))
    if scale < 1:  # the size given, not the factor: OpenCV then derives the factor exactly
        shape = (round(gray.shape[1] * scale), round(gray.shape[0] * scale))
        gray = cv2.resize(gray, shape, interpolation=cv2.INTER_AREA)
    feats = loc.extract(gray, params.max_features, cp.track_first_octave,
                        params.max_image_size, device)  # fmt: skip
    # back to the frame's pixels (COLMAP's convention: a pixel's centre at + 0.5 scales)
    feats.xy = feats.xy * [photo.width / gray.shape[1], photo.height / gray.shape[0]]
    return feats, time.perf_counter() - sift


def _continue(loc, clip, frames, fresh, step, intrinsics, params, cp, cancel) -> None:
    """Frames not localized next to a localized one, from it in the direction ``step``
    (-1: backwards, the frames before it; +1: forwards, the frames after it), each in turn,
    so that a localized frame leads on to the next: an ambiguous frame takes its one
    candidate the camera can have reached from the neighbour's pose (``_keep_place``), else
    the frame is tracked from that pose (moved on at the velocity from the neighbour's own
    neighbour when that one is localized). Only from ``fresh`` neighbours (poses new since
    the frame was last tried from that side); the frames this localizes become ``fresh``.
    Backwards, a clip that starts on a reused facade (ambiguous cold) is localized once its
    context comes into view; forwards, the frames after a run the clip's place decision
    decided (the first pass tracked them from the pose before the run, if any). The images
    of those frames are read again."""
    n = len(frames)
    order = range(n - 1, -1, -1) if step < 0 else range(n)
    todo, reach = [], False  # the frames a fresh pose can reach, through frames not localized
    for k in order:
        if frames[k].raw.localized:
            reach = bool(fresh[k])
        elif reach:
            todo.append(k)
    if not todo:
        return
    need = {frames[k].frame.index for k in todo}
    grays = {frame.index: gray for frame, gray in clip.frames(skip=set(clip.indices) - need)
             if gray is not None}  # fmt: skip
    for k in todo:
        check(cancel)
        near, far = frames[k - step], frames[k - 2 * step] if 0 <= k - 2 * step < n else None
        if not (fresh[k - step] and near.raw.localized):
            continue
        f = frames[k]
        prev = (near.frame.time, near.raw.cam_from_world)
        if f.raw.status == "ambiguous":  # its cold candidates, from the neighbour's pose
            _keep_place(f.raw, prev, f.frame.time, cp)
        if not f.raw.localized:
            before = (far.frame.time, far.raw.cam_from_world) if far and far.raw.localized else None
            camera = (intrinsics, "given") if intrinsics else (near.raw.intrinsics,
                                                               near.raw.focal_source)  # fmt: skip
            t, cpu = time.perf_counter(), time.process_time()
            photo = Photo(
                Path(f.frame.file or f.frame.name), clip.width, clip.height, grays[f.frame.index]
            )
            raw = _track(loc, photo, f.frame, prev, before, camera, params, cp)
            so_far = f.raw.timings.get("total", 0.0), f.raw.timings.get("cpu", 0.0)
            total = so_far[0] + time.perf_counter() - t, so_far[1] + time.process_time() - cpu
            if not raw.localized:  # a tracking that failed is the frame's cost too
                f.raw.timings["total"], f.raw.timings["cpu"] = total
                continue
            side = "next" if step < 0 else "previous"
            raw.photo, raw.reason = f.frame.name, f"tracked from the {side} frame"
            # the frame's whole cost, and apart what it cost before this tracking (its cold
            # localization, its share of the pooling, trackings that failed)
            raw.timings["total"], raw.timings["cpu"] = total
            raw.timings["earlier"], raw.timings["earlier_cpu"] = so_far
            f.raw = raw
        fresh[k] = True


def _pool_runs(loc, clip, frames, fresh, intrinsics, params, cp, cancel) -> list[dict]:
    """The frames still ambiguous, in runs between the same places, decided by their
    evidence pooled (``pool``): a decided run's frames localized at its place, each at its
    hypothesis' tracked pose (and set in ``fresh``); the JSON of every run's decision. The
    images are read again."""
    ambiguous = [k for k, f in enumerate(frames) if f.raw.status == "ambiguous"]
    if not ambiguous:
        return []
    t, cpu = time.perf_counter(), time.process_time()
    need = {frames[k].frame.index for k in ambiguous}
    feats = {}
    for frame, gray in clip.frames(skip=set(clip.indices) - need):
        check(cancel)
        if gray is not None:
            photo = Photo(Path(frame.file or frame.name), clip.width, clip.height, gray)
            feats[frame.index] = _track_features(loc, photo, params, cp)[0]
    runs, i = [], 0
    while i < len(ambiguous):
        check(cancel)
        j = i
        while j + 1 < len(ambiguous) and ambiguous[j + 1] == ambiguous[j] + 1:
            j += 1
        ks = ambiguous[i : j + 1]
        hyps = frames[ks[0]].raw.posed_candidates()
        cameras = [intrinsics or h.intrinsics for h in hyps]
        if any(c is None for c in cameras):
            i = j + 1
            continue
        centres = [[projection_center(c.cam_from_world) for c in frames[k].raw.posed_candidates()]
                   for k in ks]  # fmt: skip
        tracks = pool.track_hypotheses(
            loc.index, [feats[frames[k].frame.index] for k in ks],
            [frames[k].frame.time for k in ks], [h.cam_from_world for h in hyps], cameras,
            centres, params, cp,
        )  # fmt: skip
        n = len(tracks[0])
        if n:
            runs.append((ks[:n], tracks, cameras))
        i += max(n, 1)
    model, out, names = loc.model, [], [f.frame.name for f in frames]
    for ks, tracks, cameras in runs:
        d = pool.decide(tracks, loc.index, ks, len(runs), params)
        out.append(d.to_json(names))
        if d.decided is None:
            continue
        u = d.evidence[d.decided].unique
        why = (f"ambiguous alone; the clip's place decision over {len(ks)} frames "
               f"({frames[ks[0]].frame.name} … {frames[ks[-1]].frame.name}): unique support "
               f"{u.support} of {u.predicted} (chance {u.expected:.1f}), log10 p "
               f"{d.log10_p:.1f} ≤ {d.level:.1f}")  # fmt: skip
        camera = cameras[d.decided]
        for k, s in zip(ks, tracks[d.decided], strict=True):
            ft = feats[frames[k].frame.index]
            got = pool.posed(loc.index, ft, s, camera, params)
            if got is None:
                continue
            cfw, feature, point = got
            r = frames[k].raw
            r.status, r.cam_from_world, r.intrinsics, r.reason = "localized", cfw, camera, why
            r.num_inliers, r.margin = len(point), d.level - d.log10_p
            r.inlier_xy, r.inlier_xyz = ft.xy[feature], model.xyz[point]
            r.inlier_point_ids = model.point_ids[point]
            err = reprojection_errors(cfw, camera, r.inlier_xy, r.inlier_xyz)
            r.mean_reprojection_error = float(err.mean())
            fresh[k] = True
    share = (time.perf_counter() - t) / len(ambiguous), (time.process_time() - cpu) / len(ambiguous)
    for k in ambiguous:  # the pooling's cost, shared by the frames it was for
        timings = frames[k].raw.timings
        timings["pooling"] = share[0]
        timings["total"] = timings.get("total", 0.0) + share[0]
        timings["cpu"] = timings.get("cpu", 0.0) + share[1]
    return out


def _keep_place(raw: LocalizationResult, last: tuple[float, np.ndarray], now: float,
                cp: ClipParams) -> None:  # fmt: skip
    """An ambiguous frame whose candidates include exactly one place the camera can have
    reached since (or, backwards, before) the ``last`` pose: that place (the clip's
    continuity decides the twin)."""
    prev_t, prev = last
    dt = max(abs(now - prev_t), 1e-6)
    reachable = [
        r for r in raw.posed_candidates()
        if np.linalg.norm(projection_center(r.cam_from_world) - projection_center(prev))
        <= cp.max_speed * dt and angle_deg(r.cam_from_world[:, :3], prev[:, :3]) <= cp.max_turn * dt
    ]  # fmt: skip
    if len(reachable) == 1:
        chosen = reachable[0]
        raw.status, raw.cam_from_world = "localized", chosen.cam_from_world
        raw.intrinsics = chosen.intrinsics or raw.intrinsics
        raw.num_inliers, raw.inlier_xy = chosen.num_inliers, chosen.inlier_xy
        raw.inlier_xyz, raw.inlier_point_ids = chosen.inlier_xyz, chosen.inlier_point_ids
        raw.reason = "ambiguous; the one candidate within the clip's speed of the neighbouring pose"


def _clip_intrinsics(frames: list[FrameResult], p: LocalizeParams, cp: ClipParams):
    """(the clip's intrinsics, their source) when none are given; None when the focal
    changes during the clip (the frames' EXIF focals differ, or ``cp.zoom`` with estimated
    focals): each frame then keeps its own. Estimated per frame otherwise: the median
    focal, and every localized frame re-solved with it fixed (P3P RANSAC on its inliers)."""
    posed = [f for f in frames if f.raw.localized and f.raw.intrinsics is not None]
    if not posed:
        return None, ""
    sources = {f.raw.focal_source for f in posed}
    first = posed[0].raw.intrinsics
    focals = {f.raw.intrinsics.fx for f in posed}
    if sources != {"estimated"}:  # EXIF (or given) focal of the frames
        source = sources.pop() if len(sources) == 1 else "exif"
        return (first, source) if len(focals) == 1 else (None, source)
    if cp.zoom:
        return None, "estimated"
    fixed = with_focal(first, float(np.median([f.raw.intrinsics.fx for f in posed])))
    for f in posed:
        r = f.raw
        if len(r.inlier_xy) < p.min_inliers:
            continue
        pose = estimate_pose(r.inlier_xy, r.inlier_xyz, fixed, False, p)
        if pose is not None and pose.num_inliers >= p.min_inliers:
            r.cam_from_world, r.intrinsics = pose.cam_from_world, fixed
            r.inlier_xy, r.inlier_xyz = (
                r.inlier_xy[pose.inlier_mask],
                r.inlier_xyz[pose.inlier_mask],
            )
            r.inlier_point_ids = r.inlier_point_ids[pose.inlier_mask]
            r.num_inliers = pose.num_inliers
        else:  # its inliers do not hold at the clip's focal: not a pose of this clip
            r.status = "not_localized"
            r.reason = f"not re-solved at the clip's focal {fixed.fx:.1f}"
    return fixed, "estimated"


def with_focal(camera: Intrinsics, focal: float) -> Intrinsics:
    """``camera`` with its focal length(s) set to ``focal``."""
    cam = camera.to_pycolmap()
    values = np.asarray(cam.params, np.float64)
    values[list(cam.focal_length_idxs())] = focal
    return Intrinsics(camera.model, camera.width, camera.height, tuple(float(v) for v in values))


def _finish(frames: list[FrameResult], camera: Intrinsics | None, cp: ClipParams,
            p: LocalizeParams) -> None:  # fmt: skip
    """Smooth the path, set every frame's status, final pose and reprojection errors.

    The smoother may move a localized frame's centre only within that frame's own
    confidence region, per direction: {c : (c − ĉ)ᵀ Λ (c − ĉ) ≤ χ²₃(0.99)}, ĉ the centre's
    least-squares estimate from the frame's inliers and Λ its information
    (``centre_estimate``) divided by ``INFORMATION_DEFLATION``. The frame takes the point of
    that region nearest the smoothed centre (the smoothed centre itself when inside; a view
    down a street moves freely along the height or depth its points hardly fix, not across
    what they fix), its rotation re-solved there on its inliers; it keeps its own pose when
    the fit is not ``COMPATIBLE`` with it (the smoother lags real motion there). A frame is
    an outlier (``interpolated``, the fit between its neighbours) only
    when the smoother gave it no weight, the fit is outside its confidence region, and,
    even moved within that region, the clip's speed bound (``max_speed``, ``max_turn``)
    forbids its pose from every posed neighbour's or reaching it from them needs more than
    ``max_accel``: a jump to a twin or off the path and back, not a fast move."""
    if len(frames) == 0:
        return
    posed = np.array([f.raw.localized for f in frames], bool)
    times = np.array([f.frame.time for f in frames])
    poses = [f.raw.cam_from_world if ok else np.eye(3, 4)
             for f, ok in zip(frames, posed, strict=True)]  # fmt: skip
    rot = np.array([m[:, :3] for m in poses])
    centre = np.array([projection_center(m) for m in poses])
    path = smooth_path(times, rot, centre, posed, cp.smooth_window)
    idx = np.flatnonzero(posed)
    estimates: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # none: the poses as they are
    for k in idx if cp.smooth_window else []:
        r = frames[k].raw
        if _has_inliers(r):
            est = centre_estimate(r.cam_from_world, camera or r.intrinsics, r.inlier_xy,
                                  r.inlier_xyz)  # fmt: skip
            if est is not None:
                estimates[int(k)] = est
    own_focal = [k for k in idx if frames[k].raw.intrinsics is not None]
    for k, f in enumerate(frames):
        if path.fitted[k]:
            fit = path.rotation[k]
            f.cam_from_world = np.hstack([fit, (-fit @ path.center[k])[:, None]])
            f.intrinsics = camera or _focal_at(k, frames, times, own_focal)
        if not posed[k]:
            f.status = "interpolated" if path.fitted[k] else "lost"
            continue
        r = f.raw
        intr = camera or r.intrinsics
        f.intrinsics = intr
        own = _has_inliers(r)
        if own:
            f.reprojection_before = _mean_error(r.cam_from_world, intr, r)
        at, inside = r.cam_from_world, False
        if f.cam_from_world is not None and k in estimates:
            est, info = estimates[k]
            info = info / INFORMATION_DEFLATION
            target = path.center[k]
            d2 = float((target - est) @ info @ (target - est))
            inside = d2 <= CHI2_3_99
            if d2 <= COMPATIBLE * CHI2_3_99:
                c = nearest_in_region(target, est, info)
                at = _at_centre(c, path.rotation[k], intr, r)
        moved = [*poses[:k], at, *poses[k + 1 :]]  # its pose as near the fit as it allows
        f.outlier = bool(path.outlier[k]) and not inside and _implausible(k, idx, times, moved, cp)
        if f.outlier:
            f.status = "interpolated"
            f.intrinsics = camera or _focal_at(k, frames, times, [j for j in own_focal if j != k])
        else:
            f.status = "localized"
            f.cam_from_world = at
        if own and f.cam_from_world is not None:
            f.reprojection_after = _mean_error(f.cam_from_world, intr, r)


def _has_inliers(r: LocalizationResult) -> bool:
    """Whether the frame's result carries its inliers (photo xy and model xyz, paired)."""
    return bool(len(r.inlier_xy)) and r.inlier_xyz.shape == (len(r.inlier_xy), 3)


def _focal_at(k: int, frames: list[FrameResult], times: np.ndarray, own: list[int]):
    """Frame ``k``'s own intrinsics (if in ``own``), or the focal interpolated in time
    between the ``own`` frames' (linear)."""
    if k in own:
        return frames[k].raw.intrinsics
    if not own:
        return None
    focal = np.interp(times[k], times[own], [frames[j].raw.intrinsics.fx for j in own])
    return with_focal(frames[own[0]].raw.intrinsics, float(focal))


CHI2_3_99 = 11.34  # the 99 % quantile of χ² with 3 degrees of freedom (a centre's)
# The Fisher information from the pixel residuals alone overstates how well a centre is
# fixed: it leaves out the model points' own errors, which consecutive frames share. On the
# clips of seeds 0-2 (357 frames) the true centre's (c − ĉ)ᵀ Λ (c − ĉ) is 1.6-1.75 × χ²₃'s
# quantiles up to the 95th and 2.7 × at the 99th: Λ divided by 2.7 puts the truth inside its
# 99 % region for 99 % of those frames.
INFORMATION_DEFLATION = 2.7
# The fit is a candidate for a frame's centre only when their difference passes the 99 %
# test with its covariance at most twice the frame's (the fit at least as precise as one
# frame): (c̃ − ĉ)ᵀ Λ (c̃ − ĉ) ≤ 2 χ²₃(0.99). Beyond, the smoother does not follow the motion
# there (the fox clip, 1 frame/s handheld: 500 to 4·10⁶; seeds 0-2's clips: at most 16) and
# the frame keeps its own pose.
COMPATIBLE = 2.0
ROTATION_ITERATIONS = 5
STEP = 1e-6  # radians and model units: the numerical Jacobians' step
GAUSS_NEWTON_ITERATIONS = 3


def _projector(intr: Intrinsics, xy: np.ndarray, xyz: np.ndarray):
    """The inliers' reprojection residuals (2n,) of a camera (rotation R world-to-camera,
    centre c): ``residuals(R, c)``, 1e3 each when a point falls behind the camera."""
    camera = intr.to_pycolmap()

    def residuals(rot: np.ndarray, centre: np.ndarray) -> np.ndarray:
        cam = (xyz - centre) @ rot.T
        if (cam[:, 2] <= 0).any():
            return np.full(2 * len(xy), 1e3)
        return (np.asarray(camera.img_from_cam(cam), np.float64) - xy).ravel()

    return residuals


def centre_estimate(cam_from_world: np.ndarray, intr: Intrinsics, xy: np.ndarray,
                    xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:  # fmt: skip
    """The camera centre's least-squares estimate from the inliers' reprojection errors and
    its Fisher information (3, 3): Gauss-Newton from the frame's pose over the rotation and
    the centre (JᵀJ / σ², σ² the residuals' variance per coordinate), the rotation then
    marginalized (the Schur complement). The information is small along a direction the
    points hardly constrain (the depth of a view down a street, a height traded for a
    pitch). None with fewer than 7 inliers."""
    n = len(xy)
    if n <= 6:
        return None
    residuals = _projector(intr, xy, xyz)
    rot, centre = cam_from_world[:, :3], projection_center(cam_from_world)
    for _ in range(GAUSS_NEWTON_ITERATIONS):
        res = residuals(rot, centre)
        jac = np.stack(
            [(residuals(exp_so3(d) @ rot, centre) - res) / STEP for d in np.eye(3) * STEP]
            + [(residuals(rot, centre + d) - res) / STEP for d in np.eye(3) * STEP], 1
        )  # fmt: skip
        step = np.linalg.lstsq(jac, -res, rcond=None)[0]
        rot, centre = exp_so3(step[:3]) @ rot, centre + step[3:]
    res = residuals(rot, centre)
    var = max(float(res @ res) / (2 * n - 6), 1e-12)
    h = jac.T @ jac / var
    rr, rc, cc = h[:3, :3], h[:3, 3:], h[3:, 3:]
    return centre, cc - rc.T @ np.linalg.solve(rr + 1e-12 * np.eye(3), rc)


def nearest_in_region(target: np.ndarray, centre: np.ndarray, info: np.ndarray,
                      bound: float = CHI2_3_99) -> np.ndarray:  # fmt: skip
    """The point nearest ``target`` in the confidence region {c : (c − centre)ᵀ info
    (c − centre) ≤ bound} of a centre: ``target`` itself when inside, else on the region's
    boundary, moved freely along the directions the frame hardly constrains (Lagrange:
    yᵢ = bᵢ / (1 + μλᵢ) in info's eigenbasis, μ by bisection)."""
    lam, vec = np.linalg.eigh(info)
    lam = np.maximum(lam, 0.0)
    b = vec.T @ (target - centre)
    if float(lam @ b**2) <= bound:
        return target
    lo, hi = 0.0, 1.0
    while float(lam @ (b / (1 + hi * lam)) ** 2) > bound:
        hi *= 4
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if float(lam @ (b / (1 + mid * lam)) ** 2) > bound else (lo, mid)
    return centre + vec @ (b / (1 + hi * lam))


def _at_centre(centre: np.ndarray, rotation: np.ndarray, intr: Intrinsics,
               r: LocalizationResult) -> np.ndarray:  # fmt: skip
    """The frame's pose with its centre at ``centre`` and its rotation re-solved there on
    its inliers (Gauss-Newton from ``rotation``)."""
    residuals = _projector(intr, r.inlier_xy, r.inlier_xyz)
    rot = rotation
    for _ in range(ROTATION_ITERATIONS):
        res = residuals(rot, centre)
        jac = np.stack([(residuals(exp_so3(d) @ rot, centre) - res) / STEP
                        for d in np.eye(3) * STEP], 1)  # fmt: skip
        delta = np.linalg.lstsq(jac, -res, rcond=None)[0]
        rot = exp_so3(delta) @ rot
        if np.linalg.norm(delta) < 1e-9:
            break
    return np.hstack([rot, (-rot @ centre)[:, None]])


def _implausible(k: int, idx: np.ndarray, times, poses, cp: ClipParams) -> bool:
    """Frame ``k``'s pose is beyond the speed bound from each posed neighbour, or its centre's
    acceleration between them (the second divided difference) beyond ``max_accel``: a jump
    off the path and back that no camera makes."""
    at = np.searchsorted(idx, k)
    near = [int(idx[j]) for j in (at - 1, at + 1) if 0 <= j < len(idx) and idx[j] != k]
    if not near:
        return False
    c = [projection_center(poses[j]) for j in (near[0], k, near[-1])]
    if len(near) == 2:
        t0, t1, t2 = times[near[0]], times[k], times[near[1]]
        accel = 2 * ((c[2] - c[1]) / (t2 - t1) - (c[1] - c[0]) / (t1 - t0)) / (t2 - t0)
        if np.linalg.norm(accel) > cp.max_accel:
            return True
    for j in near:
        dt = max(abs(times[k] - times[j]), 1e-6)
        moved = np.linalg.norm(projection_center(poses[k]) - projection_center(poses[j]))
        turned = angle_deg(poses[k][:, :3], poses[j][:, :3])
        if moved <= cp.max_speed * dt and turned <= cp.max_turn * dt:
            return False
    return True


def _mean_error(cam_from_world, intrinsics, r: LocalizationResult) -> float:
    """Mean reprojection error of the frame's inliers at the pose."""
    err = reprojection_errors(cam_from_world, intrinsics, r.inlier_xy, r.inlier_xyz)
    return float(np.mean(np.minimum(err, 1e6)))


def _done(loc: Localizer, stream: ResultStream | None) -> dict[str, LocalizationResult]:
    """The frames of an earlier run of this clip, by name, their inliers' 3D points restored."""
    if stream is None:
        return {}
    out = {}
    model = loc.model
    for record in stream.records(sorted(stream.offsets)):
        r = LocalizationResult.from_json(record["result"])
        ids = r.inlier_point_ids
        at = np.clip(np.searchsorted(model.point_ids, ids), 0, max(len(model.point_ids) - 1, 0))
        if len(ids) and (model.point_ids[at] == ids).all():
            r.inlier_xyz = model.xyz[at]
        else:
            r.inlier_xy = np.zeros((0, 2))
        out[r.photo] = r
    return out


def _pose_json(cam_from_world: np.ndarray) -> dict:
    return {
        "qvec": rotmat_to_qvec(cam_from_world[:, :3]).tolist(),
        "tvec": cam_from_world[:, 3].tolist(),
        "center": projection_center(cam_from_world).tolist(),
    }


def _num(v: float) -> float | None:
    return None if not np.isfinite(v) else round(float(v), 4)
