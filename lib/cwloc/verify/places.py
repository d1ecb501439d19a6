"""The place check: never a silent wrong camera at a reused facade, nor from a weak pose.

*Hypotheses* are every place the photo may show: the method's best pose; the best pose on
the matches it leaves out; and one pose per place where the look-alikes of its matches on
repeated structure stand, its inliers and its guided matches (:func:`look_alike_places`).
Each is verified by guided matching
(``guided.py``): support on unique and on repeated structure, against what chance gives.

*Held-out unique inliers* (:func:`held_out`): a pose's own inliers agree with it by
construction and are no evidence for it. But a context photo's unique structure is mostly
among its inliers (a sliver beside a reused facade), so leaving them all out left the true
place no unique support. The pose is refitted on its inliers on repeated structure alone
(when they are ``min_inliers`` or more) and the guided matching, at that pose, tests its
unique points like any other predicted point: that pose was not fitted to them, so a
feature near a unique point's projection matches it by chance with the p_i of
``guided.py``. (RANSAC chose which place's facade the pose stands at with the unique
matches counted: every other place of the facade is a hypothesis too, tested alike.)

*Decision*, at false-alarm rate α (``verify_alpha``) per photo. Each of the 2H positive
tests (H hypotheses; unique and repeated structure) is made at α / 2H: by Bonferroni, the
chance that a pose whose support chance explains passes any of them is at most α. At a pose
fitted to unique matches the tests' trials are photo cells, not points (:func:`trial_cell`).

- No hypothesis supported beyond chance: ``not_localized`` (a weak or wrong pose).
- The *decided* place: the one whose unique structure is found beyond chance, the
  strongest by p-value. It is reported when every other supported place is *ruled out*:
  by its positive evidence, relative (its p-value ≤ α / 2H × the other place's own
  unique-support p-value: a reused facade's points the model holds at one copy only leak
  unique support to a twin, so the decided place must beat the other's as well as chance),
  in either of two forms, each at half that level (Bonferroni): both places with all their
  inliers left out (``Candidate.guided_evidence``); or the decided place at its held-out
  pose but without the unique points the other place explains as its copy
  (``Candidate.against``, :func:`twin_explained`: moved by the world map between the two
  poses they stand amid the other's repeated points, so they may be that facade strip the
  model holds at one copy only), against the stronger of the other's two. Or it is ruled
  out by negative evidence: the unique points the other place predicts are found
  improbably less often than at the decided place's rate on the same points
  (``Candidate.against``; log10 P ≤ log10 α / 2H, ``guided.Support.log10_ruled_out``). A
  place not ruled out makes the photo ``ambiguous``, with every such place a candidate.
- A place decides only when it finds its own unique points at a rate its repeated points
  make plausible (``explains_its_unique``): a twin across the street posed on the photo's
  reused facade finds most of that facade's points but only its chance share of the unique
  surroundings it predicts, and a few unflagged points of the facade can still carry its
  unique-support p-value past the level.
- No unique support anywhere: ``ambiguous``, the candidates every place whose repeated
  structure is found beyond chance and not ruled out (its unique points at
  ``UNIQUE_RATE_SHARE`` × the rate the best place's repeated points are found: the share
  ``explains_its_unique`` allows a true place; at the full rate the true place was ruled
  out in 9 ambiguous context photos, cw 6 and global 3, on seeds 0-4:
  ``scripts/bench/diag_places.py``).

The unique points' flag (``LocIndex.point_repeated``) misses some reused structure (a
point whose twin the model lacks), so unique support alone cannot decide between twins:
the negative evidence must rule the other place out. With ``place_check`` off the best
pose is reported, as the papers do."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pycolmap

from cwloc.cw.index import LocIndex
from cwloc.cw.repetition import MAX_DISTANCE, NEIGHBOURS
from cwloc.model.camera import Intrinsics, projection_center, rotmat_to_qvec
from cwloc.nn import gather, row_norms
from cwloc.params import LocalizeParams
from cwloc.verify.guided import (
    Evidence,
    GuidedMatches,
    Prediction,
    claim_around,
    evidence,
    guided_matches,
    measure_chance,
    predict,
    repeated_share,
)
from cwloc.verify.pose import (
    MIN_INLIER_RATIO,
    PoseEstimate,
    estimate_pose,
    refine_pose,
    reprojection_errors,
)

CLAIM_COUNT = 3  # a place claims the features with this many of its inliers and repeated
# matches in the 3 × 3 cells of side CLAIM_CELL × verify_radius around them (see
# guided.claim_around)
CLAIM_CELL = 3.0  # measured on the realistic streets (BENCH_STREET seeds 0-4, cw and global):
# at 1 a twin kept unique support from its unflagged points on the photo's reused facade
# (global wrote a no-context photo 9 m off, turned 180°, seed 1); at 3 no wrong pose, for 5
# of cw's 110 context photos (ambiguous instead). The same cells are the binomial tests'
# trials at a pose fitted to unique matches (``trial_cell``)
LOOK_ALIKE_QUERIES = 64  # matches on repeated structure whose look-alikes are searched
# (evenly sampled from the best pose's inliers, then its guided matches)
TRANSFER_MIN = 4  # look-alike pairs a rigid map between two places needs (3 fix it)
TRANSFER_TOLERANCE = 0.05  # × the place radius: a look-alike pair agrees with the map
TRANSFER_TRIALS = 200  # RANSAC samples of the rigid map
# A place explains its unique points when finding that few of them is not improbable
# (log10 P > SELF_LEVEL) at UNIQUE_RATE_SHARE × the rate its repeated points are found at.
# Measured on the realistic streets (BENCH_STREET seeds 0-4, cw and global, and vfgf on seed
# 3): of 112 true places with unique support at log10 p ≤ -4, the lowest log10 P was -1.6
# (at share 0.5: -10, so half the rate rejects true places); the two wrong places that
# passed the unique test gave -3.5 and -4.3 (vfgf wrote the second 14 m off, turned 180°).
# A true place failing this test is left a candidate (ambiguous), never reported wrongly.
UNIQUE_RATE_SHARE = 0.25
SELF_LEVEL = -3.0


@dataclass(eq=False)
class Candidate:
    """A pose at one place, the matches it was fitted to, and its evidence."""

    pose: PoseEstimate
    feature: np.ndarray  # photo feature per match
    point: np.ndarray  # model point per match
    unique: np.ndarray  # (P,) bool view of ``LocIndex.point_repeated`` negated
    evidence: Evidence | None = None
    guided: tuple[Prediction, GuidedMatches] | None = None  # see :func:`guide`
    fitted: np.ndarray | None = None  # (matches,) bool: those the evidence leaves out
    guided_evidence: Evidence | None = None  # the same with all its inliers left out
    against: dict = field(default_factory=dict)  # other Candidate → this one's evidence
    # without the unique points the other explains as its copy (:func:`twin_explained`);
    # set when its unique support is beyond the level (a place that may decide)
    log10_ruled_out: float = 0.0  # log10 P(support this low if the photo showed this place)
    verdict: str = ""  # reported | candidate | ruled out | not beyond chance

    @property
    def inliers(self) -> np.ndarray:
        return self.pose.inlier_mask

    @property
    def num_inliers(self) -> int:
        return self.pose.num_inliers

    @property
    def center(self) -> np.ndarray:
        return projection_center(self.pose.cam_from_world)

    def to_json(self) -> dict:
        cfw = self.pose.cam_from_world
        out = {
            "qvec": rotmat_to_qvec(cfw[:, :3]).tolist(),
            "tvec": cfw[:, 3].tolist(),
            "center": self.center.tolist(),
            "num_inliers": self.num_inliers,
            "context_inliers": int(self.unique[self.point[self.inliers]].sum()),
            "intrinsics": self.pose.intrinsics.to_dict(),
            "verdict": self.verdict,
            "ruled_out_p": 10**self.log10_ruled_out,
            "log10_ruled_out": round(self.log10_ruled_out, 2),
        }
        if self.evidence is not None:
            out["unique"] = self.evidence.unique.to_json()
            out["repeated"] = self.evidence.repeated.to_json()
        return out


@dataclass
class Verdict:
    """``candidates[0]`` is the pose to report (or the best of an ambiguous photo)."""

    status: str  # localized | ambiguous | not_localized
    candidates: list[Candidate]
    margin: float = 0.0  # decades by which the deciding p-value passed α / 2H (inf: p = 0)
    rejected: list[Candidate] = field(default_factory=list)  # hypotheses ruled out
    reason: str = ""
    level: float = 0.0  # log10 α / 2H, the level every p-value was tested at


def find_rival(
    index: LocIndex, xy: np.ndarray, xyz: np.ndarray, best: PoseEstimate, camera: Intrinsics,
    estimate_focal: bool, p: LocalizeParams,
) -> PoseEstimate | None:  # fmt: skip
    """The best pose on the matches ``best`` leaves out, if it stands at another place
    (camera centres farther apart than the index's place radius). A rival needs
    ``p.min_inliers`` of them: RANSAC stops when a pose of that inlier ratio would have been
    found at its confidence (when there is no rival, it ran to its 10,000-trial cap). The
    photo has one focal length: with it estimated, the rival is posed by P3P at the best
    pose's (P4Pf's 4-point samples ran to the cap on 18-89 left-out matches of the 1M-view
    scene) and keeps ``focal_estimated``, so a kept rival's focal is refined on its guided
    matches (:func:`refine_on_guided`)."""
    keep = ~best.inlier_mask
    if keep.sum() < p.min_inliers:
        return None
    ratio = max(MIN_INLIER_RATIO, p.min_inliers / keep.sum())
    focal_from = best.intrinsics if estimate_focal else camera
    pose = estimate_pose(xy[keep], xyz[keep], focal_from, False, p, ratio)
    if pose is None or pose.num_inliers < p.min_inliers:
        return None
    gap = np.linalg.norm(projection_center(pose.cam_from_world)
                         - projection_center(best.cam_from_world))  # fmt: skip
    if gap <= index.place_radius:
        return None
    mask = np.zeros(len(xy), dtype=bool)
    mask[np.flatnonzero(keep)[pose.inlier_mask]] = True
    return PoseEstimate(pose.cam_from_world, pose.intrinsics, mask, estimate_focal)


def look_alike_pairs(
    index: LocIndex, desc: np.ndarray, best: Candidate, photo_xy: np.ndarray,
    p: LocalizeParams,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """(features, their points, the look-alike points) of the best pose's matches on
    repeated structure, its inliers and its guided matches (:func:`guide`: the model holds
    a reused facade's points at each place only where its cameras saw them, so the few
    inliers rarely have twins at every place): model views among each feature's
    ``NEIGHBOURS`` nearest, of points farther than the place radius, within the look-alike
    distance of ``repetition.py`` or as close as the ratio test could not tell apart
    (≤ d₁ / τ)."""
    none = (np.zeros(0, np.int64),) * 3
    pred, found = guide(index, best, photo_xy, desc, p)
    f = np.r_[best.feature[best.inliers], found.feature[found.found]]
    pt = np.r_[best.point[best.inliers], pred.points[found.found]]
    f, pt = f[index.point_repeated[pt]], pt[index.point_repeated[pt]]
    if len(f) < TRANSFER_MIN:
        return none
    pick = np.linspace(0, len(f) - 1, min(len(f), LOOK_ALIKE_QUERIES)).astype(int)
    f, pt = f[pick], pt[pick]
    k = min(NEIGHBOURS, len(index.descriptors))
    idx, d2 = index.flann.knnSearch(desc[f], k, params={"checks": index.params.nn_checks})
    dist = np.sqrt(np.maximum(d2, 0))
    other = index.model.view_point[np.maximum(idx, 0)].astype(np.int64)
    xyz = index.model.xyz
    far = np.linalg.norm(xyz[other] - xyz[pt][:, None], axis=2) > index.place_radius
    close = dist <= np.maximum(MAX_DISTANCE, dist[:, :1] / p.tau)
    rows, cols = np.nonzero(far & close & (idx >= 0))
    pairs = np.unique(np.stack([f[rows], pt[rows], other[rows, cols]], 1), axis=0)
    return tuple(pairs.T) if len(pairs) else none


def look_alike_places(
    index: LocIndex, desc: np.ndarray, best: Candidate, photo_xy: np.ndarray,
    p: LocalizeParams,
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:  # fmt: skip
    """The look-alike pairs (:func:`look_alike_pairs`) at each other place where they stand.
    A place: the clusters within the place radius of the cluster seeing most look-alikes,
    most voted first, at most ``max_places`` − 1 of them."""
    mf, ms, mp = look_alike_pairs(index, desc, best, photo_xy, p)
    clusters, owner = gather(index.point_clusters, index.point_cluster_start, mp)
    centers = index.cluster_centers
    taken = [best.center]
    left = np.ones(len(mf), dtype=bool)
    places = []
    while len(places) < p.max_places - 1 and left.any():
        votes = np.bincount(clusters[left[owner]], minlength=index.num_clusters)
        gap = np.linalg.norm(centers[:, None] - np.array(taken)[None], axis=2).min(1)
        votes[gap <= index.place_radius] = 0
        c = int(votes.argmax())
        if votes[c] < TRANSFER_MIN:
            break
        near = np.linalg.norm(centers - centers[c], axis=1) <= index.place_radius
        member = np.zeros(len(mf), dtype=bool)
        member[owner[near[clusters]]] = True
        member &= left
        places.append((mf[member], ms[member], mp[member]))
        left &= ~member
        taken.append(centers[c])
    return places


def rigid_transfer(
    src: np.ndarray, dst: np.ndarray, tolerance: float, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:  # fmt: skip
    """(R, t, inliers) of the rigid map dst ≈ R src + t (Kabsch on 3 pairs in RANSAC, then
    on all inliers); None with fewer than ``TRANSFER_MIN`` pairs agreeing within
    ``tolerance``."""
    if len(src) < TRANSFER_MIN or not _may_agree(src, dst, tolerance):
        return None
    rng = np.random.default_rng(seed)
    idx = rng.random((TRANSFER_TRIALS, len(src))).argpartition(2, axis=1)[:, :3]
    rot, shift = _kabsch(src[idx], dst[idx])
    err = row_norms(np.einsum("tij,nj->tni", rot, src) + shift[:, None] - dst)
    inliers = err[np.argmax((err < tolerance).sum(1))] < tolerance
    for _ in range(2):  # refit on the inliers
        if inliers.sum() < TRANSFER_MIN:
            return None
        rot1, shift1 = _kabsch(src[inliers][None], dst[inliers][None])
        rot1, shift1 = rot1[0], shift1[0]
        inliers = row_norms(src @ rot1.T + shift1 - dst) < tolerance
    return (rot1, shift1, inliers) if inliers.sum() >= TRANSFER_MIN else None


def _may_agree(src: np.ndarray, dst: np.ndarray, tolerance: float) -> bool:
    """Whether ``TRANSFER_MIN`` pairs can agree with one rigid map, a necessary condition
    checked before RANSAC: two pairs within ``tolerance`` of a map keep their distance to
    within 2 × ``tolerance`` (a rigid map keeps distances), so pairs that agree are a clique
    of the graph of distance-keeping pairs, inside its (``TRANSFER_MIN`` − 1)-core. With no
    such core no map has that many inliers and :func:`rigid_transfer` gives None, as its
    RANSAC would: on scene M's queries 55 of its 75 calls, 60 of which found no map."""
    keeps = np.abs(row_norms(src[:, None] - src[None]) - row_norms(dst[:, None] - dst[None]))
    graph = keeps < 2 * tolerance * (1 + 1e-9)  # the margin absorbs rounding: never stricter
    np.fill_diagonal(graph, False)
    alive = np.ones(len(src), dtype=bool)
    while alive.sum() >= TRANSFER_MIN:
        weak = alive & (graph[:, alive].sum(1) < TRANSFER_MIN - 1)
        if not weak.any():
            return True
        alive &= ~weak
    return False


def _kabsch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched least-squares rotations and translations b ≈ R a + t: (T, n, 3) → (T, 3, 3),
    (T, 3)."""
    ca, cb = a.mean(1, keepdims=True), b.mean(1, keepdims=True)
    u, _, vt = np.linalg.svd(np.einsum("tni,tnj->tij", a - ca, b - cb))
    d = np.sign(np.linalg.det(np.einsum("tji,tkj->tik", vt, u)))
    vt = vt * np.stack([np.ones_like(d), np.ones_like(d), d], 1)[:, :, None]
    rot = np.einsum("tji,tkj->tik", vt, u)
    return rot, cb[:, 0] - np.einsum("tij,tj->ti", rot, ca[:, 0])


def hypotheses(
    index: LocIndex, photo_xy: np.ndarray, desc: np.ndarray, feature: np.ndarray,
    point: np.ndarray, best: PoseEstimate, camera: Intrinsics, estimate_focal: bool,
    p: LocalizeParams,
) -> list[Candidate]:  # fmt: skip
    """The best pose, its rival and the look-alikes' places, at distinct places. At a
    look-alikes' place the pose is the best pose moved by the rigid map from the matched
    points to their look-alikes (how a reused facade stands at the other place)."""
    unique = ~index.point_repeated
    out = [Candidate(best, feature, point, unique)]
    first = out[0]
    xy, xyz = photo_xy[feature], index.model.xyz[point]
    rival = find_rival(index, xy, xyz, best, camera, estimate_focal, p)
    if rival is not None:
        out.append(Candidate(rival, feature, point, unique))
    tolerance = TRANSFER_TOLERANCE * index.place_radius
    model_xyz = index.model.xyz
    for f, src, dst in look_alike_places(index, desc, first, photo_xy, p):
        if len(out) >= p.max_places:
            break
        fit = rigid_transfer(model_xyz[src], model_xyz[dst], tolerance, p.seed)
        if fit is None:
            continue
        rot, shift, _ = fit
        cfw = best.cam_from_world
        moved = cfw[:, :3] @ rot.T
        cam_from_world = np.hstack([moved, (cfw[:, 3] - moved @ shift)[:, None]])
        center = projection_center(cam_from_world)
        if min(np.linalg.norm(c.center - center) for c in out) <= index.place_radius:
            continue
        err = reprojection_errors(cam_from_world, best.intrinsics, photo_xy[f], model_xyz[dst])
        pose = PoseEstimate(cam_from_world, best.intrinsics, err < p.max_error,
                            best.focal_estimated)  # fmt: skip
        out.append(Candidate(pose, f, dst, unique))
    return out


def twin_explained(
    index: LocIndex, h: Candidate, other: Candidate, pred: Prediction, other_pred: Prediction
) -> np.ndarray:  # fmt: skip
    """The unique points ``h`` predicts that ``other`` explains as its copy of a reused
    facade: moved by the twin map between the two poses (to the world point ``other`` sees
    where ``h`` sees it), they stand amid the points ``other`` predicts, most of them
    repeated (the neighbourhood of ``guided.repeated_share``). Such a point may be one the
    model holds at ``h``'s copy of the facade only (its flag missed it): what ``h`` finds
    there the photo shows at ``other`` too."""
    points = pred.points[~index.point_repeated[pred.points]]
    if not len(points) or not len(other_pred.points):
        return points[:0]
    a, b = h.pose.cam_from_world, other.pose.cam_from_world
    moved = (index.model.xyz[points] @ a[:, :3].T + a[:, 3] - b[:, 3]) @ b[:, :3]
    share = repeated_share(index, other_pred.points,
                           index.point_repeated[other_pred.points], moved)  # fmt: skip
    return points[share >= 0.5]


def held_out(
    index: LocIndex, h: Candidate, photo_xy: np.ndarray, p: LocalizeParams
) -> tuple[np.ndarray, Intrinsics, np.ndarray]:  # fmt: skip
    """(cam_from_world, intrinsics, the matches it is fitted to) of the pose ``h``'s
    evidence is judged at: refitted (pycolmap's refinement, the focal kept) on its inliers on
    repeated structure alone when they are ``p.min_inliers`` or more, so its inliers on
    unique structure are evidence like any predicted point (module docstring); else ``h``'s
    pose and all its inliers."""
    fit = h.inliers & index.point_repeated[h.point]
    if fit.sum() < p.min_inliers or fit.sum() == h.num_inliers:
        return h.pose.cam_from_world, h.pose.intrinsics, h.inliers
    camera = h.pose.intrinsics.to_pycolmap()
    ans = pycolmap.refine_absolute_pose(
        pycolmap.Rigid3d(h.pose.cam_from_world), np.asarray(photo_xy[h.feature], np.float64),
        np.asarray(index.model.xyz[h.point], np.float64), fit[:, None], camera,
        pycolmap.AbsolutePoseRefinementOptions(),
    )  # fmt: skip
    if ans is None:
        return h.pose.cam_from_world, h.pose.intrinsics, h.inliers
    return ans["cam_from_world"].matrix(), h.pose.intrinsics, fit


def guide(
    index: LocIndex, h: Candidate, photo_xy: np.ndarray, desc: np.ndarray, p: LocalizeParams
) -> tuple[Prediction, GuidedMatches]:  # fmt: skip
    """The points ``h`` predicts visible at its held-out pose (:func:`held_out`) and their
    guided matches to the photo's features that are not its fitted matches' (``guided.py``),
    computed once per hypothesis: the best pose's serve its look-alikes' search too."""
    if h.guided is None:
        cfw, intr, h.fitted = held_out(index, h, photo_xy, p)
        pred = predict(index, cfw, intr, p)
        usable = np.setdiff1d(np.arange(len(photo_xy)), h.feature[h.fitted])
        desc8 = desc.astype(np.uint8)  # the photo's SIFT as extracted (uint8, like the model's)
        measure_chance(index, pred, desc8, usable, p)
        h.guided = (pred, guided_matches(index, pred, photo_xy, desc8, usable, p))
    return h.guided


def refine_on_guided(
    h: Candidate, points: np.ndarray, features: np.ndarray, photo_xy: np.ndarray,
    index: LocIndex, p: LocalizeParams,
) -> None:  # fmt: skip
    """Refine a kept place's pose on its matches and its guided matches (``points`` matched
    to ``features``): the guided matching finds several times the matches a method's
    budget (N_B) leaves, all predicted by the pose, so the pose it reports is fitted to
    the whole view of the place. Its matches whose feature the guided matching matched
    again are replaced."""
    keep = ~np.isin(h.feature, features)
    feature = np.r_[h.feature[keep], features]
    point = np.r_[h.point[keep], points]
    pose = refine_pose(h.pose, photo_xy[feature], index.model.xyz[point], p)
    if pose is not h.pose:
        h.pose, h.feature, h.point = pose, feature, point


def repeated_region(
    fitted: np.ndarray, found: GuidedMatches, photo_xy: np.ndarray, p: LocalizeParams
) -> np.ndarray:  # fmt: skip
    """The features a place's repeated structure explains: those its pose was ``fitted``
    to, and those :func:`guided.claim_around` gives around them and its guided matches on
    repeated structure (``CLAIM_COUNT`` of them in cells of ``CLAIM_CELL`` ×
    ``verify_radius``). Used by the place check and by the clip's pooled decision."""
    anchors = np.r_[fitted, found.repeated_features]
    around = claim_around(anchors, photo_xy, CLAIM_CELL * p.verify_radius, CLAIM_COUNT)
    return np.union1d(fitted, around)


def trial_cell(index: LocIndex, h: Candidate, p: LocalizeParams) -> float:
    """The side of the photo cells ``h``'s binomial tests count as trials (``guided._support``):
    ``CLAIM_CELL`` × ``verify_radius`` when its pose was fitted to matches on unique
    structure, else 0 (each point a trial). RANSAC aligned the model to the photo where
    those matches stand, so the points around them are found together or not at all: a
    photo that resembles the model at one spot (a shop sign with the model's word in the
    model's font) is matched there point after point. A pose refitted on repeated
    structure alone (:func:`held_out`) was not aligned on its unique points: they stay
    trials of their own (measured on the realistic streets: README, "Never a silent wrong
    camera")."""
    unique_fit = (~index.point_repeated[h.point[h.fitted]]).any()  # h.fitted: set by guide
    return CLAIM_CELL * p.verify_radius if unique_fit else 0.0


def explains_its_unique(h: Candidate) -> bool:
    """Whether the place finds its unique points at a rate its repeated points make
    plausible (module docstring; the constants above)."""
    u, r = h.evidence.unique, h.evidence.repeated
    if not u.predicted or not r.predicted:
        return True
    return u.log10_ruled_out(UNIQUE_RATE_SHARE * r.rate) > SELF_LEVEL


def verify_place(
    index: LocIndex, photo_xy: np.ndarray, desc: np.ndarray, feature: np.ndarray,
    point: np.ndarray, best: PoseEstimate, camera: Intrinsics, estimate_focal: bool,
    p: LocalizeParams,
) -> Verdict:  # fmt: skip
    """Decide between every place the photo may show (module docstring)."""
    if p.place_check == "off":
        first = Candidate(best, feature, point, ~index.point_repeated, verdict="reported")
        return Verdict("localized", [first])
    hyps = hypotheses(index, photo_xy, desc, feature, point, best, camera, estimate_focal, p)
    preds, matches = [], []
    for h in hyps:
        pred, found = guide(index, h, photo_xy, desc, p)
        matches.append(found)
        region = repeated_region(h.feature[h.inliers], found, photo_xy, p)
        pred.claimed = np.union1d(pred.claimed, region)
        preds.append(pred)
    claims = []  # per hypothesis: the features the others claim, its trials' cell
    for i, h in enumerate(hyps):
        others = [preds[j].claimed for j in range(len(hyps)) if j != i]
        claimed = np.unique(np.concatenate(others)) if others else np.zeros(0, np.int64)
        cell = trial_cell(index, h, p)
        claims.append((claimed, cell))
        h.evidence = evidence(index, preds[i], matches[i], h.point[h.fitted], claimed, cell)
        h.guided_evidence = evidence(index, preds[i], matches[i], h.point[h.inliers], claimed,
                                     cell)  # fmt: skip
    level = math.log10(p.verify_alpha / (2 * len(hyps)))  # log10 α / 2H
    for i, h in enumerate(hyps):  # a place that may decide: its support against each other
        if h.evidence.unique.log10_p > level:
            continue
        claimed, cell = claims[i]
        for j, other in enumerate(hyps):
            if j == i:
                continue
            explained = twin_explained(index, h, other, preds[i], preds[j])
            left = np.union1d(h.point[h.fitted], explained)
            h.against[other] = (evidence(index, preds[i], matches[i], left, claimed, cell)
                                if len(explained) else h.evidence)  # fmt: skip
    verdict = decide(hyps, level)
    for h in verdict.candidates:
        i = hyps.index(h)
        refine_on_guided(h, preds[i].points[matches[i].found],
                         matches[i].feature[matches[i].found], photo_xy, index, p)  # fmt: skip
    if verdict.status == "ambiguous":  # the pose fitted to the most inliers first: the one
        verdict.candidates.sort(key=lambda h: -h.num_inliers)  # the sanity check sees
    return verdict


def decide(hyps: list[Candidate], level: float) -> Verdict:
    """The decision between the verified hypotheses at ``level`` (log10 α / 2H; module
    docstring), on their evidence alone: sets each one's verdict and ``log10_ruled_out``."""
    ps = {id(h): (h.evidence.unique.log10_p, h.evidence.repeated.log10_p) for h in hyps}
    supported = [h for h in hyps if min(ps[id(h)]) <= level]
    if not supported:
        ev = min(hyps, key=lambda h: min(ps[id(h)])).evidence
        for h in hyps:
            h.verdict = "not beyond chance"
        return Verdict("not_localized", [], level - min(ps[id(hyps[0])]), hyps,
                       f"support not beyond chance: unique {ev.unique.support} of "
                       f"{ev.unique.predicted} (chance {ev.unique.expected:.1f}), repeated "
                       f"{ev.repeated.support} of {ev.repeated.predicted} (chance "
                       f"{ev.repeated.expected:.1f})", level)  # fmt: skip
    decided = [h for h in supported if ps[id(h)][0] <= level and explains_its_unique(h)]
    kind = 0 if decided else 1  # unique, else repeated structure
    top = min(decided or supported, key=lambda h: ps[id(h)][kind])
    kept, rejected = [top], []
    for h in hyps:
        if h is top:
            continue
        # the rate h's unique points are held to: the decided place's, on its unique points
        # h does not explain as its copy; else the share of the best place's repeated rate
        # a true place's unique points reach at least
        ev = top.against.get(h, top.evidence)  # set for every place that may decide
        rate = ev.unique.rate if decided else UNIQUE_RATE_SHARE * top.evidence.repeated.rate
        h.log10_ruled_out = h.evidence.unique.log10_ruled_out(rate)
        # the decided place's unique support beyond h's own, in two forms (module docstring)
        beyond = min(top.guided_evidence.unique.log10_p - h.guided_evidence.unique.log10_p,
                     ev.unique.log10_p - min(h.evidence.unique.log10_p,
                                             h.guided_evidence.unique.log10_p))  # fmt: skip
        if min(ps[id(h)]) > level:
            h.verdict = "not beyond chance"
        elif decided and beyond <= level - math.log10(2):  # each form at half the level
            h.verdict = "ruled out"  # the decided place's unique support, beyond h's own
        elif h.log10_ruled_out <= level:
            h.verdict = "ruled out"  # it predicts unique structure the photo does not show
        else:
            h.verdict = "candidate"
        (kept if h.verdict == "candidate" else rejected).append(h)
    ambiguous = not decided or len(kept) > 1
    top.verdict = "candidate" if ambiguous else "reported"
    margin = level - ps[id(top)][kind]
    return Verdict("ambiguous" if ambiguous else "localized", kept, margin, rejected, "", level)
