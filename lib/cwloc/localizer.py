"""Localize photos against an indexed COLMAP model: photo → features → matches → pose."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path

import numpy as np

from cwloc.cw.index import LocIndex, open_index
from cwloc.errors import Cancelled, CwlocError
from cwloc.matches import Matches, QueryGeometry
from cwloc.methods import METHODS
from cwloc.model.camera import Intrinsics
from cwloc.model.reader import resolve_paths
from cwloc.nn import gather
from cwloc.p2f.model_points import index_for
from cwloc.params import IndexParams, LocalizeParams
from cwloc.photo.extract_process import ExtractionProcess
from cwloc.photo.passes import MatchPool, PassRecord, extract_pass, sift_passes
from cwloc.photo.read import Features, Photo, exif_intrinsics, extract_gray, open_photo, sift_device
from cwloc.photo.refine import refine_at_full_resolution
from cwloc.progress import CancelToken, ProgressFn, check, report
from cwloc.results import LocalizationResult
from cwloc.verify.places import verify_place
from cwloc.verify.pose import (
    PoseEstimate,
    default_intrinsics,
    estimate_pose,
    reprojection_errors,
)
from cwloc.verify.sanity import distinct_inliers, implausible_pose

log = logging.getLogger(__name__)

TOP = 5  # clusters / images listed in a result
# Distinct inliers a pose of fewer than ``min_inliers`` needs to be a hypothesis of the place
# check (``_not_a_hypothesis``): the largest minimal sample of the pose solvers (the DLT's 6
# points; P3P and P4Pf need 3 and 4), so that the pose is more than the sample it was solved
# from.
WEAK_MIN_DISTINCT = 6
DEGENERATE_REFITS = 3  # RANSAC runs again without a degenerate pose's inliers (``_fit_pose``)


class Hooks:
    """Explicit instrumentation points of one localization, for per-stage statistics (the
    benchmark's). The defaults change nothing; a subclass may observe or memoize."""

    def features(self, gray: np.ndarray, options: tuple, extract: Callable[[], Features]):
        """The SIFT features of ``gray`` with ``options`` (max features, first octave, max
        image size, device): ``extract()`` computes them."""
        return extract()

    def matches(self, matches: Matches) -> None:
        """Sees the 2D–3D matches the method hands on (before a later pass merges in the
        matches of the earlier ones)."""


NO_HOOKS = Hooks()


class Localizer:
    """An indexed model, ready for queries; thread-safe for one query at a time.

    ``isolate_extraction`` runs SIFT in a child process so that a GUI thread keeps running
    while a worker thread localizes (pycolmap's extractor holds the GIL)."""

    def __init__(self, index: LocIndex, isolate_extraction: bool = False) -> None:
        self.index = index
        self._extraction = ExtractionProcess() if isolate_extraction else None

    @classmethod
    def open(
        cls,
        model: Path,
        database: Path | None = None,
        index_params: IndexParams = IndexParams(),
        cache_dir: Path | None = None,
        progress: ProgressFn | None = None,
        cancel: CancelToken | None = None,
        isolate_extraction: bool = False,
    ) -> Localizer:
        paths = resolve_paths(model, database)
        index = open_index(paths, index_params, cache_dir, progress, cancel)
        return cls(index, isolate_extraction)

    def close(self) -> None:
        """Stop the extraction process, if any."""
        if self._extraction is not None:
            self._extraction.close()

    def extract(self, gray: np.ndarray, *options) -> Features:
        """SIFT of ``gray`` (options of ``extract_gray``), in the extraction process if any."""
        return (self._extraction.extract if self._extraction else extract_gray)(gray, *options)

    def cpu_time(self) -> float:
        """CPU seconds of this process and of its extraction process's SIFT (a child's time
        is not in ``time.process_time``)."""
        return time.process_time() + (self._extraction.cpu_seconds if self._extraction else 0.0)

    @property
    def model(self):
        return self.index.model

    @property
    def key(self) -> str:
        return self.index.key

    def localize(
        self,
        photo: Path | Photo,
        params: LocalizeParams = LocalizeParams(),
        intrinsics: Intrinsics | None = None,
        progress: ProgressFn | None = None,
        cancel: CancelToken | None = None,
        hooks: Hooks = NO_HOOKS,
    ) -> LocalizationResult:
        """Never raises for a bad photo (status ``error``); raises Cancelled when cancelled.
        ``photo``: a file, or a decoded :class:`Photo` (a clip's frame)."""
        name = str(photo.path if isinstance(photo, Photo) else photo)
        result = LocalizationResult(name, "not_localized", method=params.method,
                                    params=params.to_dict())  # fmt: skip
        start = time.perf_counter()
        try:
            source = photo if isinstance(photo, Photo) else Path(photo)
            self._run(source, params, intrinsics, result, progress, cancel, hooks)
        except Cancelled:
            raise
        except CwlocError as err:
            result.status, result.reason = "error", str(err)
        except Exception as err:  # a bug must not end a batch: this photo fails, the rest run
            log.exception("%s: internal error", photo)
            result.status, result.reason = "error", f"internal error: {type(err).__name__}: {err}"
        result.timings["total"] = time.perf_counter() - start
        log.info("%s: %s %s", result.name, result.status, result.reason)
        return result

    def _run(self, path, params, intrinsics, result, progress, cancel, hooks) -> None:
        """Anytime resolution (photo/passes.py): SIFT passes from coarse to fine until one
        is localized; the result is that pass's, with the passes' times and features."""
        report(progress, "reading photo", 0.0)
        photo = path if isinstance(path, Photo) else open_photo(path)
        camera, source = _choose_intrinsics(photo, intrinsics, params.focal_mode)
        passes = sift_passes(params, max(photo.width, photo.height))
        pool, records, attempts = MatchPool(), [], []
        for i, sift in enumerate(passes):
            check(cancel)
            attempt = LocalizationResult(result.photo, "not_localized", method=params.method,
                                         params=result.params)  # fmt: skip
            step = _pass_progress(progress, i, len(passes))
            record = self._pass(photo, sift, camera, source, params, attempt, pool, step, cancel,
                                hooks)  # fmt: skip
            records.append(record)
            attempts.append(attempt)
            if attempt.localized:
                break
        for f in fields(attempt):  # the result is the last pass's, timed over all passes
            setattr(result, f.name, getattr(attempt, f.name))
        result.timings = {}
        for a in attempts:
            for stage, seconds in a.timings.items():
                result.timings[stage] = result.timings.get(stage, 0.0) + seconds
        result.passes = [r.to_json() for r in records]
        result.image_size = records[-1].image_size
        if result.localized and len(records) < len(passes) and params.refine_megapixels:
            check(cancel)
            report(progress, "refining at full resolution", 0.95)
            self._refine(photo, params, result)
        report(progress, "done", 1.0)

    def _refine(self, photo: Photo, params: LocalizeParams, result: LocalizationResult) -> None:
        """The coarse pass's pose refined on full-resolution SIFT (photo/refine.py); kept as
        it was when the refinement finds too few matches or the sanity checks object."""
        coarse = PoseEstimate(result.cam_from_world, result.intrinsics,
                              np.ones(result.num_inliers, bool),
                              result.focal_source == "estimated")  # fmt: skip
        ids = np.searchsorted(self.model.point_ids, result.inlier_point_ids)
        pose, points, xy, record = refine_at_full_resolution(
            self.index, photo, coarse, result.image_size, ids, result.inlier_xy, params,
            self.extract, self.cpu_time,
        )  # fmt: skip
        result.timings["refinement"] = record.seconds
        if pose is not None and implausible_pose(self.index, pose.cam_from_world, points, xy,
                                                 params.min_inliers):  # fmt: skip
            pose, record.inliers, record.full_resolution_inliers = None, 0, 0
        result.refinement = record.to_json()
        log.info("%s: full-resolution refinement: %d crops, %d features, %d matches, %d "
                 "inliers in %.2f s", photo.path.name, record.crops, record.features,
                 record.matches, record.inliers, record.seconds)  # fmt: skip
        if pose is None:
            return
        xyz = self.model.xyz[points]
        result.cam_from_world, result.intrinsics = pose.cam_from_world, pose.intrinsics
        result.num_inliers = len(points)
        result.inlier_xy, result.inlier_xyz = xy, xyz
        result.inlier_point_ids = self.model.point_ids[points]
        err = reprojection_errors(pose.cam_from_world, pose.intrinsics, xy, xyz)
        result.mean_reprojection_error = float(err.mean())

    def _pass(self, photo, sift, camera, source, params, attempt, pool, progress, cancel, hooks):
        """One SIFT pass and the localization from its features (and the pool's matches)."""
        device = sift_device(params.sift_device, sift.max_features, sift.first_octave)
        record = PassRecord(0, sift.first_octave, sift.max_features, 1, device)
        record.start(self.cpu_time)
        report(progress, f"SIFT at {sift.max_image_size} px", 0.1)
        t = time.perf_counter()

        def hooked(gray: np.ndarray, *options) -> Features:
            return hooks.features(gray, options, lambda: self.extract(gray, *options))

        feats, record.reduction = extract_pass(photo, sift, params.sift_device, hooked)
        record.sift_seconds = time.perf_counter() - t
        side = max(photo.width, photo.height) / record.reduction
        record.image_size = int(min(side, sift.max_image_size))
        record.features = len(feats.xy)
        attempt.timings["features"] = record.sift_seconds
        self._localize(feats, camera, source, params, attempt, pool, progress, cancel, hooks)
        record.stop(self.cpu_time)
        record.status, record.num_inliers = attempt.status, attempt.num_inliers
        log.info("%s: pass at %d px, first octave %d: %d features, %s in %.2f s",
                 photo.path.name, record.image_size, sift.first_octave, record.features,
                 attempt.status, record.seconds)  # fmt: skip
        return record

    def _localize(self, feats, camera, source, params, result, pool, progress, cancel, hooks):
        result.counts["features"] = len(feats.xy)
        if len(feats.xy) < params.min_inliers:
            result.reason = f"only {len(feats.xy)} features in the photo"
            return
        check(cancel)
        report(progress, "matching", 0.5)
        query = QueryGeometry(feats.xy, camera, source == "estimated")
        desc = feats.descriptors.astype(np.float32)
        index = index_for(self.index, params)  # model_points: full, or the K-cover P^c
        matches = METHODS[params.method](index, desc, params, query)
        hooks.matches(matches)
        feats, desc, matches = pool.merge(feats, desc, matches)  # the coarser passes' matches
        result.counts.update(matches.counts)
        result.timings.update(matches.timings)
        _rank(self.index, matches, result)
        check(cancel)
        report(progress, "RANSAC", 0.8)
        t = time.perf_counter()
        xy, xyz = feats.xy[matches.feature], self.model.xyz[matches.point]
        estimate_focal = source == "estimated"
        pose = _fit_pose(xy, xyz, matches.point, camera, estimate_focal, params)
        result.timings["ransac"] = time.perf_counter() - t
        result.counts["ransac_inliers"] = 0 if pose is None else pose.num_inliers
        report(progress, "place check", 0.9)
        problem = _not_a_hypothesis(pose, matches.point, xy, params)
        if problem:
            result.reason = problem
            return
        t, cpu = time.perf_counter(), time.process_time()
        verdict = verify_place(self.index, feats.xy, desc, matches.feature, matches.point, pose,
                               camera, estimate_focal, params)  # fmt: skip
        result.timings["verification"] = time.perf_counter() - t
        result.timings["verification_cpu"] = time.process_time() - cpu
        result.candidates = [c.to_json() for c in verdict.candidates]
        result.rejected = [c.to_json() for c in verdict.rejected]
        result.margin = verdict.margin
        if verdict.status == "not_localized":
            result.reason = verdict.reason
            if pose.num_inliers < params.min_inliers:
                result.reason = f"a weak pose ({pose.num_inliers} inliers): {verdict.reason}"
            return
        best = verdict.candidates[0]
        pose, inl = best.pose, best.inliers
        xy, xyz, points = feats.xy[best.feature], self.model.xyz[best.point], best.point
        problem = implausible_pose(self.index, pose.cam_from_world, points[inl], xy[inl],
                                   params.min_inliers)  # fmt: skip
        if problem:  # sanity: few distinct inliers, camera far off or seeing them from behind
            result.reason = problem
            return
        result.status = verdict.status
        result.cam_from_world = pose.cam_from_world
        result.intrinsics = pose.intrinsics
        result.focal_source = source
        result.num_inliers = int(inl.sum())
        result.inlier_xy = xy[inl]
        result.inlier_xyz = xyz[inl]
        result.inlier_point_ids = self.model.point_ids[points[inl]]
        err = reprojection_errors(pose.cam_from_world, pose.intrinsics, xy[inl], xyz[inl])
        result.mean_reprojection_error = float(err.mean())


def _fit_pose(
    xy: np.ndarray, xyz: np.ndarray, points: np.ndarray, camera: Intrinsics,
    estimate_focal: bool, params: LocalizeParams,
) -> PoseEstimate | None:  # fmt: skip
    """RANSAC's pose (Alg. 4). Inliers fewer than ``WEAK_MIN_DISTINCT`` distinct as points or
    as pixels constrain no pose: one point matched at co-located keypoints, or the copies of
    a reused facade's point standing in line with the camera and matched at one feature
    (counted as 10-15 inliers of 1-3 distinct on the realistic streets). RANSAC then runs
    again without them, ``DEGENERATE_REFITS`` times at most."""
    keep = np.arange(len(xy))
    pose = estimate_pose(xy, xyz, camera, estimate_focal, params)
    for _ in range(DEGENERATE_REFITS):
        if (
            pose is None
            or distinct_inliers(points[keep][pose.inlier_mask], xy[keep][pose.inlier_mask])
            >= WEAK_MIN_DISTINCT
        ):
            break
        rest = keep[~pose.inlier_mask]
        again = estimate_pose(xy[rest], xyz[rest], camera, estimate_focal, params)
        if again is None:
            break
        keep, pose = rest, again
    if pose is None or len(keep) == len(xy):
        return pose
    mask = np.zeros(len(xy), dtype=bool)
    mask[keep[pose.inlier_mask]] = True
    return PoseEstimate(pose.cam_from_world, pose.intrinsics, mask, pose.focal_estimated)


def _not_a_hypothesis(
    pose: PoseEstimate | None, points: np.ndarray, xy: np.ndarray, params: LocalizeParams
) -> str | None:
    """Why the RANSAC pose goes to no place check; None when it does. With the place check
    on, a *weak* pose (fewer than ``min_inliers`` inliers, ``WEAK_MIN_DISTINCT`` distinct)
    is a hypothesis like any other: guided matching at it finds the structure it predicts
    (a reused facade whose matches the ratio test lost to their look-alikes), the check's
    binomial test decides, and a pose is reported only re-solved on those matches with
    ``min_inliers`` distinct inliers (``sanity.py``)."""
    found = 0 if pose is None else pose.num_inliers
    if pose is not None and found >= params.min_inliers:
        return None
    if pose is not None and params.place_check == "on":
        inl = pose.inlier_mask
        if distinct_inliers(points[inl], xy[inl]) >= WEAK_MIN_DISTINCT:
            return None
    return f"{found} inliers of {len(xy)} matches (need {params.min_inliers})"


def _choose_intrinsics(
    photo: Photo, given: Intrinsics | None, focal_mode: str
) -> tuple[Intrinsics, str]:
    """(starting camera, source): ``given`` > EXIF > estimated in RANSAC."""
    camera, source = given, "given"
    if camera is not None and (camera.width, camera.height) != (photo.width, photo.height):
        raise CwlocError(
            f"{photo.path}: intrinsics are for {camera.width}x{camera.height} but the photo is "
            f"{photo.width}x{photo.height} (as displayed, after EXIF orientation)"
        )
    if camera is None:
        camera, source = exif_intrinsics(photo), "exif"
    if camera is None:
        if focal_mode == "known":
            raise CwlocError(f"{photo.path}: focal_mode 'known' but no intrinsics given or in EXIF")
        return default_intrinsics(photo.width, photo.height), "estimated"
    if focal_mode == "estimate":
        return camera, "estimated"
    return camera, source


def _pass_progress(progress: ProgressFn | None, i: int, n: int) -> ProgressFn:
    """Progress of pass ``i`` of ``n`` as a share of the whole photo."""

    def pass_progress(stage: str, fraction: float) -> None:
        report(progress, f"pass {i + 1}/{n}: {stage}", (i + fraction) / n)

    return pass_progress


def _rank(index: LocIndex, matches: Matches, result: LocalizationResult) -> None:
    votes = matches.cluster_votes
    if len(votes):
        top = np.argsort(-votes)[:TOP]
        result.top_clusters = [(int(c), float(votes[c])) for c in top if votes[c] > 0]
    if len(matches.point):
        images, _ = gather(index.point_images, index.point_image_start, matches.point)
        counts = np.bincount(images, minlength=index.model.num_images)
        top = np.argsort(-counts)[:TOP]
        names = index.model.image_names
        result.top_images = [(names[i], float(counts[i])) for i in top if counts[i] > 0]
