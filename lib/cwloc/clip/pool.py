"""A clip-level place decision: Lowe's binomial test (IJCV 2004, Sec. 7.4; ``verify.guided``)
on the evidence of a run of frames pooled, for frames that no single one decides.

A run: consecutive frames the place check left ``ambiguous`` between the same places. Each
candidate place of its first frame is a *hypothesis*, tracked through the run with the
prior's guided matching of ``track`` (the pose moved on at its last velocity, the points it
predicts matched near their projections, the speed bound), its pose fitted to the matches
on repeated structure only: both twins explain those, and the unique points stay evidence
the pose never saw. The run ends where a hypothesis is lost or a frame's cold candidate
stands at none of them (the frames after it start a new run).

*Repeated relative to the run's places* (``shared``). The index flags a point repeated
when a look-alike of it stands anywhere in the model at another place; between the run's
places it is repeated only where another hypothesis' pose predicts model structure (in the
convex hull of its predicted points' projections: its look-alike may be there). A flagged
point outside every other place's region is structure none of them explains, evidence
like a unique point: a unique facade whose points have look-alikes elsewhere (generic
window parts) beside a twin with nothing at the same spot (the end of its row). A run of
one place keeps the flag. A region by the places' predicted points alone (3 projections
in the 3 × 3 cells of ``places.CLAIM_CELL`` × ``verify_radius`` around a point, as
``guided.claim_around``) has holes where the two copies' models hold different points: on
the benchmark street of seed 2 the walk's twin across the street was decided there, on
its copy-only points of the reused facade (3 frames, then 6 more by continuity).

*Pooling.* At each frame's fitted pose the points predicted visible are matched again
(``guided_matches``). Over the run a model point counts once, not once per frame: the same
point re-found in the next frame is not new evidence (on the realistic streets' clips a
found point is found again in most frames of its run), and neither is a chance match to the
same unrelated feature. Each point is judged in one frame, chosen before its matches are
looked at: the one where its projection is nearest the image centre; found or not there,
and by chance with that frame's p_i = 1 − (1 − q)^m (``guided``). Unique support counts the
found points whose feature no other hypothesis claims in that frame (``evidence``), nor the
region of the hypothesis' own (shared) repeated structure (``places.repeated_region``): what
a twin posed on the same facade would claim, whether or not the run has that twin among
its hypotheses (a run of one place has no other to claim it).

*Decision*, at the clip's false-alarm rate α (``verify_alpha``): with H hypotheses and R
runs in the clip, each run's H unique-support tests are made at α / HR (Bonferroni). A
place is decided when its pooled unique support is beyond chance at that level and every
other hypothesis is ruled out as the place check rules one out: by the decided place's
positive evidence (its p-value ≤ the level × the other's own), or by negative evidence (the
unique points the other predicts are found improbably less often than at the decided
place's rate, ``Support.log10_ruled_out``). Otherwise the run stays ambiguous. A reused
facade's points that the model holds at one place only (their flag says unique) stand in
the region the facade's repeated matches explain: they do not count."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from cwloc.cw.index import LocIndex
from cwloc.model.camera import Intrinsics, projection_center
from cwloc.params import ClipParams, LocalizeParams
from cwloc.photo.read import Features
from cwloc.verify.guided import (
    Evidence,
    GuidedMatches,
    Prediction,
    evidence,
    guided_matches,
    measure_chance,
    predict,
)
from cwloc.verify.places import repeated_region
from cwloc.verify.pose import PoseEstimate, estimate_pose, refine_pose, reprojection_errors
from cwloc.verify.sanity import implausible_pose

from .track import _unconfirmed, extrapolate


@dataclass
class Sighting:
    """One hypothesis in one frame: its pose fitted to its guided matches on repeated
    structure, what that pose predicts and finds, the features it claims."""

    cam_from_world: np.ndarray
    fit_feature: np.ndarray  # the matches the pose was fitted to (its RANSAC inliers)
    fit_point: np.ndarray
    pred: Prediction
    found: GuidedMatches
    offset: np.ndarray  # per predicted point: pixels from the image centre to its projection
    # set by ``relate`` once every hypothesis of the frame is posed:
    shared: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # per predicted
    # point: repeated structure relative to the run's places (``shared``)
    region: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # the features
    # its shared structure explains (``repeated_region``)
    claimed: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


@dataclass
class RunDecision:
    """The pooled test of one run: per hypothesis its pooled evidence, the decided one."""

    frames: list[int]  # positions of the run's frames in the clip
    evidence: list[Evidence]
    decided: int | None  # index of the decided hypothesis, None: still ambiguous
    level: float  # log10 α / HR
    log10_p: float  # the decided (else the best) hypothesis' pooled unique p-value
    verdicts: list[str]

    def to_json(self, names: list[str]) -> dict:
        return {
            "frames": [names[k] for k in self.frames],
            "decided": self.decided,
            "p_value": 10**self.log10_p,
            "log10_p": round(self.log10_p, 2),
            "log10_level": round(self.level, 2),
            "hypotheses": [
                {"verdict": v, "unique": e.unique.to_json(), "repeated": e.repeated.to_json()}
                for v, e in zip(self.verdicts, self.evidence, strict=True)
            ],
        }


def shared(index: LocIndex, pred: Prediction, others: list[np.ndarray]) -> np.ndarray:
    """Per point of ``pred``: repeated structure relative to the run's places. Flagged
    repeated (``LocIndex.point_repeated``) and, when the run has other places, projected
    inside the region another place's pose predicts model structure in: the convex hull of
    its predicted points' projections (``others``), since a model samples its surfaces
    sparsely and the two copies of a facade hold different points of it. A flagged point
    outside every other place's region is structure none of them explains: a unique facade
    whose points have look-alikes elsewhere (generic window parts; on the benchmark street
    of seed 1, 99 % of the walk's unique neighbour's points are flagged), evidence like a
    unique point."""
    flag = index.point_repeated[pred.points]
    if not others:
        return flag
    inside = np.zeros(len(pred.uv), bool)
    for uv in others:
        inside |= _in_hull(uv, pred.uv)
    return flag & inside


def _in_hull(corners: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Whether each of ``uv`` lies in the convex hull of ``corners`` (on no edge's outer side)."""
    if len(corners) < 3 or not len(uv):
        return np.zeros(len(uv), bool)
    hull = cv2.convexHull(corners.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    if len(hull) < 3:
        return np.zeros(len(uv), bool)
    a, edge = hull, np.roll(hull, -1, axis=0) - hull
    cross = edge[:, 0] * (uv[:, 1, None] - a[:, 1]) - edge[:, 1] * (uv[:, 0, None] - a[:, 0])
    return (cross >= 0).all(1) | (cross <= 0).all(1)


def sight(
    index: LocIndex, feats: Features, prior: np.ndarray, pred: Prediction,
    fit_on: np.ndarray, previous: np.ndarray | None, dt: float, camera: Intrinsics,
    p: LocalizeParams, cp: ClipParams,
) -> Sighting | None:  # fmt: skip
    """The hypothesis in this frame from its ``prior`` pose and what it predicts (``pred``;
    ``previous``: its pose in the frame ``dt`` seconds away, None in the run's first
    frame), its pose fitted to the matches of the points ``fit_on`` (per predicted point:
    its repeated structure relative to the run's places); None when it is lost (too few
    inliers, or beyond the speed bound). ``relate`` completes it."""
    everything = np.arange(len(feats.xy))
    desc = feats.descriptors
    if len(pred.points) < p.min_inliers:
        return None
    measure_chance(index, pred, desc, everything, p)
    wide = [cp.track_wide_radius] if cp.track_wide_radius > cp.track_radius else []
    for radius in [cp.track_radius, *wide]:
        found = guided_matches(index, pred, feats.xy, desc, everything,
                               replace(p, verify_radius=radius))  # fmt: skip
        fit = found.found & fit_on
        xy, xyz = feats.xy[found.feature[fit]], index.model.xyz[pred.points[fit]]
        pose = estimate_pose(xy, xyz, camera, False, p)
        why = _unconfirmed(pose, len(xy), prior if previous is None else previous,
                           dt if previous is not None else 1.0, p, cp)  # fmt: skip
        if not why:
            break
    if why:
        return None
    cfw = pose.cam_from_world
    fit_feature = found.feature[fit][pose.inlier_mask]
    fit_point = pred.points[fit][pose.inlier_mask]
    check = predict(index, cfw, camera, p)
    usable = np.setdiff1d(everything, fit_feature)
    measure_chance(index, check, desc, usable, p)
    near = guided_matches(index, check, feats.xy, desc, usable, p)
    offset = np.linalg.norm(check.uv - [camera.width / 2, camera.height / 2], axis=1)
    return Sighting(cfw, fit_feature, fit_point, check, near, offset)


def relate(index: LocIndex, step: list[Sighting], photo_xy: np.ndarray, p: LocalizeParams):
    """Each hypothesis' sighting of one frame against the others': its points' repeated
    structure relative to them (``shared``), the features that structure explains
    (``repeated_region``) and the features it claims."""
    for s in step:
        s.shared = shared(index, s.pred, [o.pred.uv for o in step if o is not s])
        on_shared = replace(s.found, repeated_features=s.found.feature[s.found.found & s.shared])
        s.region = repeated_region(s.fit_feature, on_shared, photo_xy, p)
        s.claimed = np.union1d(s.pred.claimed, s.region)


def track_hypotheses(
    index: LocIndex, feats: list[Features], times: list[float], starts: list[np.ndarray],
    cameras: list[Intrinsics], candidates: list[list[np.ndarray]], p: LocalizeParams,
    cp: ClipParams,
) -> list[list[Sighting]]:  # fmt: skip
    """Each start pose tracked through the frames (``feats``, at ``times``) as long as every
    one of them is and every cold candidate centre of the frame (``candidates``) stands
    within the place radius of one of them (the frame is ambiguous between the same
    places): per hypothesis its sightings, all of one length. In each frame a hypothesis'
    pose is fitted to its matches on structure repeated relative to the others (``shared``,
    at their prior poses)."""
    tracks: list[list[Sighting]] = [[] for _ in starts]
    for f, (ft, t) in enumerate(zip(feats, times, strict=True)):
        priors, dt = list(starts), max(abs(t - times[f - 1]), 1e-6) if f else 0.0
        for h in range(len(starts) if f else 0):
            prev = tracks[h][-1].cam_from_world
            before = tracks[h][-2].cam_from_world if f >= 2 else None
            priors[h] = extrapolate(prev, before, t - times[f - 1],
                                    times[f - 1] - times[f - 2] if f >= 2 else 0)  # fmt: skip
        preds = [predict(index, prior, camera, p)
                 for prior, camera in zip(priors, cameras, strict=True)]  # fmt: skip
        step = []
        for h, (pred, camera) in enumerate(zip(preds, cameras, strict=True)):
            fit_on = shared(index, pred, [o.uv for o in preds if o is not pred])
            previous = tracks[h][-1].cam_from_world if f else None
            s = sight(index, ft, priors[h], pred, fit_on, previous, dt, camera, p, cp)
            if s is None:
                return tracks
            step.append(s)
        relate(index, step, ft.xy, p)
        centres = np.array([projection_center(s.cam_from_world) for s in step])
        if any(np.linalg.norm(centres - c, axis=1).min() > index.place_radius
               for c in candidates[f]):  # fmt: skip
            return tracks
        for h, s in enumerate(step):
            tracks[h].append(s)
    return tracks


def posed(index: LocIndex, feats: Features, s: Sighting, camera: Intrinsics,
          p: LocalizeParams) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:  # fmt: skip
    """(pose, inlier features, inlier points) of a decided hypothesis in one frame: its pose
    refined on its fitted and its guided matches; None when implausible (``sanity``)."""
    ok = s.found.found
    feature = np.r_[s.fit_feature, s.found.feature[ok]]
    point = np.r_[s.fit_point, s.pred.points[ok]]
    xy, xyz = feats.xy[feature], index.model.xyz[point]
    pose = refine_pose(PoseEstimate(s.cam_from_world, camera, np.ones(len(xy), bool), False),
                       xy, xyz, p)  # fmt: skip
    cfw = pose.cam_from_world
    inl = reprojection_errors(cfw, camera, xy, xyz) < p.max_error
    if implausible_pose(index, cfw, point[inl], xy[inl], p.min_inliers):
        return None
    return cfw, feature[inl], point[inl]


def pooled_evidence(index: LocIndex, track: list[Sighting], others: list[list[Sighting]]):
    """One hypothesis' evidence over its sightings (module docstring): each point once, as
    the frame where its projection is nearest the image centre sees it, the features the
    other hypotheses claim in that frame, and those its own repeated structure explains,
    not counted for it; its repeated structure relative to the others' (``shared``), the
    index's flag when there are none. ``evidence`` takes one chance
    q per prediction: each point's m is restated at the run's largest q so that
    1 − (1 − q)^m is its own frame's p_i."""
    stride = 1 + max([int(s.found.feature.max(initial=-1)) for s in track]
                     + [int(s.claimed.max(initial=-1)) for t in others for s in t])  # fmt: skip
    claimed = np.concatenate([s.claimed + f * stride for t in others for f, s in enumerate(t)]
                             + [s.region + f * stride for f, s in enumerate(track)])  # fmt: skip
    points = np.concatenate([s.pred.points for s in track])
    found = np.concatenate([s.found.found for s in track])
    feature = np.concatenate(
        [np.where(s.found.found, s.found.feature + f * stride, -1) for f, s in enumerate(track)]
    )
    within = np.concatenate([s.found.within for s in track])
    chance = np.concatenate([np.full(len(s.pred.points), s.pred.chance) for s in track])
    offset = np.concatenate([s.offset for s in track])
    order = np.lexsort((offset, points))  # per point, its most central view first
    first = order[np.r_[True, points[order][1:] != points[order][:-1]]] if len(order) else order
    q = float(chance[first].max(initial=0.0))
    p_i = 1.0 - (1.0 - chance[first]) ** within[first]
    pooled = Prediction(points[first], np.zeros(0, np.int64), np.zeros((0, 2)), chance=q)
    m = np.log1p(-np.minimum(p_i, 1 - 1e-12)) / math.log1p(-min(q, 1 - 1e-12)) if q > 0 else p_i
    matches = GuidedMatches(found[first], feature[first], np.zeros(0, np.int64), m)
    fitted = np.unique(np.concatenate([s.fit_point for s in track]))
    repeated = np.concatenate([s.shared for s in track])[first] if others else None
    return evidence(index, pooled, matches, fitted, claimed, repeated=repeated)


def decide(tracks: list[list[Sighting]], index: LocIndex, frames: list[int], runs: int,
           p: LocalizeParams) -> RunDecision:  # fmt: skip
    """The pooled decision of one run between its hypotheses (module docstring)."""
    ev = [pooled_evidence(index, t, [o for o in tracks if o is not t]) for t in tracks]
    level = math.log10(p.verify_alpha / (len(tracks) * max(runs, 1)))
    ps = [e.unique.log10_p for e in ev]
    top = int(np.argmin(ps))
    rate = ev[top].unique.rate
    verdicts = []
    for h, e in enumerate(ev):
        if h == top:
            verdicts.append("best")
        elif ps[top] - ps[h] <= level or e.unique.log10_ruled_out(rate) <= level:
            verdicts.append("ruled out")
        else:  # tracked: its pose fits the repeated structure of every frame
            verdicts.append("candidate")
    decided = ps[top] <= level and "candidate" not in verdicts
    verdicts[top] = "decided" if decided else "candidate"
    return RunDecision(frames, ev, top if decided else None, level, ps[top], verdicts)
