"""Typed parameters of the offline index and of the query pipeline (defaults: the paper's)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import get_type_hints

from cwloc.errors import CwlocError

METHODS: tuple[str, ...] = ("cw", "global", "exhaustive", "vfgf", "vf", "gf")
FOCAL_MODES: tuple[str, ...] = ("auto", "known", "estimate")
# Li, Snavely & Huttenlocher's prioritized matching and its Table 2 variants (p2f.py)
P2F_METHODS: tuple[str, ...] = (
    "p2f", "f2p", "combined", "p2f-seedless", "p2f-static", "p2f-basic",
)  # fmt: skip
METHODS += P2F_METHODS
MODEL_POINTS: tuple[str, ...] = ("full", "compressed")  # all points, or the K-cover P^c
POSE_SOLVERS: tuple[str, ...] = ("p3p", "dlt6")  # P3P/P4Pf RANSAC, or 6-point DLT RANSAC
SIFT_DEVICES: tuple[str, ...] = ("auto", "cpu", "cuda")
CHOICES = {"method": METHODS, "focal_mode": FOCAL_MODES}
CHOICES |= {"model_points": MODEL_POINTS, "pose_solver": POSE_SOLVERS}
CHOICES |= {"sift_device": SIFT_DEVICES}
CHOICES |= {"place_check": ("on", "off")}

# Each field's metadata: a label and a description a person understands, the group it is
# shown in and the methods that use it. The panel, the CLI help and the headless scripts
# read them from here.
METHOD, MATCHING, BACK, RANSAC = "Method", "Matching", "Back matching", "RANSAC"
PLACE, SIFT, INDEX = "Place check", "SIFT", "Index"
GROUPS: tuple[str, ...] = (METHOD, MATCHING, BACK, RANSAC, PLACE, SIFT, INDEX)
CW = ("cw", "exhaustive")  # the methods with Alg. 3 back matching
VF, GF, P2F = ("vfgf", "vf"), ("vfgf", "gf"), P2F_METHODS


def param(default, label: str, description: str, group: str, methods=METHODS):
    """A dataclass field with its metadata (``methods``: the methods whose result it changes)."""
    meta = {"label": label, "description": description, "group": group}
    return field(default=default, metadata={**meta, "methods": tuple(methods)})


@dataclass(frozen=True)
class ParamInfo:
    name: str
    type: type
    default: object
    label: str
    description: str
    group: str
    methods: tuple[str, ...]
    choices: tuple[str, ...] | None


def param_info(cls: type) -> list[ParamInfo]:
    """The fields of a parameter dataclass with their metadata, in declaration order."""
    hints = get_type_hints(cls)
    return [
        ParamInfo(
            f.name,
            hints[f.name],
            f.default,
            f.metadata["label"],
            f.metadata["description"],
            f.metadata["group"],
            f.metadata["methods"],
            CHOICES.get(f.name),
        )  # fmt: skip
        for f in fields(cls)
    ]


@dataclass(frozen=True)
class IndexParams:
    """Offline index (Díaz & Fowlkes Sec. 3.1): FLANN kd-trees and camera-pose clusters."""

    clusters: int = param(
        50, "Camera clusters", "Spectral clusters of the co-visibility matrix that the model's "
        "cameras are grouped into (0: one cluster per image)", INDEX)  # fmt: skip
    trees: int = param(4, "Index trees", "Randomized kd-trees of the global view index", INDEX)
    nn_checks: int = param(
        64, "Repeated-structure search effort", "FLANN leaves checked per point when looking "
        "for look-alikes at other places (the place check's repeated-structure flags)",
        INDEX)  # fmt: skip
    cluster_seed: int = param(0, "Cluster seed", "k-means seed of the spectral clustering", INDEX)
    kcover_seed_k: int = param(
        5, "Seed cover K", "Seed points (Li et al.): every image covered this many times",
        INDEX, P2F_METHODS)  # fmt: skip
    kcover_seed_max: int = param(
        2000, "Seed points at most", "The seed cover stops at this many points", INDEX,
        P2F_METHODS)  # fmt: skip
    kcover_k: int = param(
        100, "Compressed model K", "Compressed model (K-cover, Li et al.): every image covered "
        "this many times; used with Model points = compressed", INDEX)  # fmt: skip
    vnn_branching: int = param(
        16, "Neighbour tree branching", "Each view's nearest other point in its cluster (v_NN) "
        "is searched, in clusters too large for exact search, in a FLANN k-means tree of this "
        "branching (0: in kd-trees, as many as Index trees)", INDEX)  # fmt: skip
    vnn_iterations: int = param(
        1, "Neighbour tree iterations", "k-means iterations per node building that tree", INDEX
    )
    vnn_checks: int = param(
        32, "Neighbour search effort", "FLANN leaves checked per 3D point when searching the "
        "v_NN of its views", INDEX)  # fmt: skip

    def __post_init__(self) -> None:
        if min(self.kcover_seed_k, self.kcover_seed_max, self.kcover_k) < 1:
            raise CwlocError("kcover_seed_k, kcover_seed_max and kcover_k must be ≥ 1")
        if self.clusters < 0:
            raise CwlocError("clusters must be ≥ 0 (0 = one cluster per image)")
        if min(self.trees, self.nn_checks, self.vnn_checks, self.vnn_iterations) < 1:
            raise CwlocError("trees, nn_checks, vnn_checks and vnn_iterations must be ≥ 1")
        if self.vnn_branching == 1 or self.vnn_branching < 0:
            raise CwlocError("vnn_branching must be ≥ 2 (0: kd-trees)")

    def key(self) -> dict:
        """What the index depends on (the K-covers are keyed by the index key and theirs)."""
        return {k: v for k, v in asdict(self).items() if not k.startswith("kcover_")}


@dataclass(frozen=True)
class LocalizeParams:
    """Query pipeline: Díaz & Fowlkes Alg. 1 (k, tau, n_f), Alg. 3 (n_b, max_clusters), Alg. 4."""

    method: str = param(
        "cw", "Method", "cw: cluster-wise ratio tests (Díaz & Fowlkes); global, exhaustive: "
        "baselines; vfgf, vf, gf: Cheng et al.'s visibility + geometry filter; p2f and its "
        "variants: Li et al.'s prioritized point-to-feature matching", METHOD)  # fmt: skip
    k: int = param(
        5, "Neighbour compared", "k-ratio test: the nearest neighbour is compared with the "
        "(k+1)-th of the whole model", MATCHING, ("cw", "global"))  # fmt: skip
    tau: float = param(
        0.7, "Ratio threshold", "Ratio-test threshold τ: a match is kept when it is this much "
        "closer than the next candidate (lower: stricter; also used by the place check)",
        MATCHING)  # fmt: skip
    n_f: int = param(
        200, "Forward matches", "Forward matching stops once this many photo features pass "
        "the k-ratio test (N_F)", MATCHING, ("cw",))  # fmt: skip
    checks: int = param(
        128, "Search effort", "FLANN leaves checked per nearest-neighbour search (more: "
        "slower, more exact)", MATCHING, [m for m in METHODS if m != "exhaustive"])  # fmt: skip
    model_points: str = param(
        "full", "Model points", "Points matched: the full model, or the compressed model "
        "(K-cover, Li et al.)", MATCHING)  # fmt: skip
    vf_num_nn: int = param(
        3, "Points per feature", "Each photo feature is matched to this many nearest distinct "
        "points (N)", MATCHING, VF)  # fmt: skip
    vf_match_ratio: float = param(
        1.0, "1-to-N ratio", "Squared-distance ratio against the (N+1)-th point (1: off)",
        MATCHING, VF)  # fmt: skip
    vf_adaptive: float = param(
        0.7, "Adaptive threshold", "A match is kept when its squared distance is below this "
        "× that to the photo's nearest other feature", MATCHING, VF)  # fmt: skip
    vf_relaxed_ratio: float = param(
        0.8, "Relaxed ratio", "Relaxed squared-distance ratio of the visibility filter",
        MATCHING, VF)  # fmt: skip
    vf_top_images: int = param(
        20, "Top images", "Model images with the most votes that the visibility filter keeps "
        "(20 for small collections, 200 at city scale)", MATCHING, VF)  # fmt: skip
    gf_t_local: float = param(
        50.0, "Local radius (m)", "Points within this many metres are locally visible; caps "
        "the cone radius", MATCHING, GF)  # fmt: skip
    gf_scale: float = param(1.0, "Model units per metre", "Scale of the model", MATCHING, GF)
    gf_alpha: float = param(
        4.0, "Cone radius factor", "Cone radius r = min(α · distance, local radius)",
        MATCHING, GF)  # fmt: skip
    gf_lambda: float = param(
        60.0, "Cone half-angle (°)", "Half-angle λ of the visibility cone", MATCHING, GF
    )
    p2f_ratio: float = param(
        0.7, "Point ratio threshold", "λ of the point-to-feature ratio test", MATCHING, P2F
    )
    p2f_omega: float = param(
        10.0, "Priority raise", "A match raises the priority of its images' points by ω / d_i",
        MATCHING, ("p2f", "p2f-seedless", "combined"))  # fmt: skip
    p2f_matches: int = param(
        100, "Matches wanted", "Stop at this many uniquely matched features (N)", MATCHING, P2F
    )
    p2f_give_up: int = param(
        500, "Give up after", "Give up after this many × N points tried", MATCHING, P2F
    )
    p2f_batch: int = param(
        100, "Points per batch", "Points searched (and priority updates applied) together",
        MATCHING, P2F)  # fmt: skip
    p2f_seed_bonus: float = param(
        1e6, "Seed priority", "Added to the seed points' priorities so they are tried first",
        MATCHING, ("p2f", "p2f-static", "combined"))  # fmt: skip
    n_b: int = param(
        200, "Back matches", "Back matching stops at this many matches (N_B)", BACK, CW
    )
    max_clusters: int = param(
        20, "Clusters at most", "Back matching visits at most this many camera clusters", BACK, CW
    )
    min_cluster_matches: int = param(
        12, "Matches to vote", "A cluster returning this many back matches votes for its "
        "neighbours", BACK, CW)  # fmt: skip
    back_checks: int = param(
        16, "Back search effort", "FLANN leaves checked in the photo's own kd-tree when back "
        "matching (also by the place check)", BACK)  # fmt: skip
    back_trees: int = param(
        2, "Back trees", "Randomized kd-trees of the photo's features for back matching (also "
        "by the place check)", BACK)  # fmt: skip
    max_error: float = param(
        6.0, "Inlier threshold (px)", "RANSAC inlier threshold ε in pixels", RANSAC
    )
    min_inliers: int = param(
        12, "Inliers needed", "A photo is localized only with at least this many inliers", RANSAC
    )
    focal_mode: str = param(
        "auto", "Focal length", "auto: the given or EXIF focal when known, else estimated in "
        "RANSAC; known: given or EXIF only; estimate: always estimated", RANSAC)  # fmt: skip
    pose_solver: str = param(
        "p3p", "Pose solver", "p3p: P3P / P4Pf LO-RANSAC; dlt6: 6-point DLT RANSAC + "
        "refinement (Li et al.)", RANSAC)  # fmt: skip
    gf_gamma: float = param(
        6.0, "Filter threshold (px)", "Reprojection inlier threshold γ of the geometry "
        "filter", RANSAC, GF)  # fmt: skip
    gf_iterations: int = param(
        1000, "Filter samples", "P3P RANSAC samples of the geometry filter", RANSAC, GF
    )
    seed: int = param(0, "Random seed", "Seed of feature sampling and RANSAC", RANSAC)
    rival_clusters: int = param(
        2, "Rival places", "Clusters at other places matched too, so a reused facade's two "
        "places are weighed (0: as in the papers)", PLACE, (*CW, *P2F))  # fmt: skip
    place_check: str = param(
        "on", "Place check", "Verify every place the photo may show by guided matching, and "
        "report a pose only when its support is beyond chance (off: the best RANSAC pose, as "
        "the papers report it)", PLACE)  # fmt: skip
    verify_alpha: float = param(
        1e-4, "False-alarm rate", "Chance per photo that a pose whose support chance explains "
        "is reported, at most (Bonferroni over the places tested)", PLACE)  # fmt: skip
    verify_images: int = param(
        16, "Predicting cameras", "Model cameras nearest a pose that predict the points it "
        "sees", PLACE)  # fmt: skip
    verify_angle: float = param(
        60.0, "Predicting angle (°)", "Those cameras look within this of the pose's direction, "
        "and saw each point from within this of the pose's ray", PLACE)  # fmt: skip
    verify_radius: float = param(
        8.0, "Guided radius (px)", "Guided matching looks this near a predicted point's "
        "projection", PLACE)  # fmt: skip
    verify_chance: float = param(
        0.01, "Guided acceptance", "Share of unrelated descriptor pairs guided matching "
        "accepts (sets its distance threshold per photo)", PLACE)  # fmt: skip
    verify_points: int = param(
        1000, "Predicted points", "Predicted points matched per place and kind of structure, "
        "at most (a random sample)", PLACE)  # fmt: skip
    max_places: int = param(
        8, "Places at most", "Places tried: the best pose's, its rival's and those where the "
        "look-alikes of its repeated structure stand", PLACE)  # fmt: skip
    max_features: int = param(8192, "Features", "SIFT features extracted from the photo", SIFT)
    max_image_size: int = param(
        3200, "Image size", "Photos are downscaled to this many pixels (longer side) before "
        "SIFT, as COLMAP does", SIFT)  # fmt: skip
    first_octave: int = param(
        -1, "First octave", "COLMAP SIFT first octave (-1 upsamples, as the database did)", SIFT
    )
    coarse_image_size: int = param(
        1024, "Coarse image size", "Anytime resolution: SIFT first runs on the photo "
        "downscaled to this size (a JPEG decoded at 1/2–1/8); only when that pass does not "
        "localize it clearly, again at twice the size, up to Image size with First octave. "
        "Photos no larger than this get one pass (0: always one pass at Image size)", SIFT,
    )  # fmt: skip
    coarse_first_octave: int = param(
        0, "Coarse first octave", "SIFT first octave of the passes before the last", SIFT
    )
    refine_megapixels: float = param(
        1.0, "Full-resolution refinement (MP)", "When a coarser pass localizes the photo, its "
        "pose is refined on SIFT in crops of the full photo around its inliers, this many "
        "megapixels of SIFT input in all, guided-matched to the model (0: off)", SIFT,
    )  # fmt: skip
    sift_device: str = param(
        "auto", "SIFT device", "auto: CUDA SIFT when pycolmap is a CUDA build, else the CPU; "
        "cpu; cuda (falls back to the CPU when unavailable)", SIFT)  # fmt: skip

    def __post_init__(self) -> None:
        self._check_p2f()
        if self.sift_device not in SIFT_DEVICES:
            raise CwlocError(f"sift_device must be one of {', '.join(SIFT_DEVICES)}")
        if self.refine_megapixels < 0:
            raise CwlocError("refine_megapixels must be ≥ 0 (0 = off)")
        if self.coarse_image_size < 0 or self.max_image_size < 16:
            raise CwlocError("coarse_image_size must be ≥ 0 (0 = off), max_image_size ≥ 16")
        if self.method not in METHODS:
            raise CwlocError(f"unknown method {self.method!r}; choose one of {', '.join(METHODS)}")
        if self.focal_mode not in FOCAL_MODES:
            raise CwlocError(f"focal_mode must be one of {', '.join(FOCAL_MODES)}")
        if not 0 < self.tau <= 1:
            raise CwlocError("tau must be in (0, 1]")
        if self.rival_clusters < 0:
            raise CwlocError("rival_clusters must be ≥ 0")
        self._check_place()
        for name in ("k", "n_f", "n_b", "max_clusters", "checks", "back_checks", "max_features"):
            if getattr(self, name) < 1:
                raise CwlocError(f"{name} must be ≥ 1")
        if self.min_inliers < 4 or self.max_error <= 0:
            raise CwlocError("min_inliers must be ≥ 4 and max_error > 0")
        for name in ("vf_num_nn", "vf_top_images", "gf_iterations"):
            if getattr(self, name) < 1:
                raise CwlocError(f"{name} must be ≥ 1")
        for name in ("vf_match_ratio", "vf_adaptive", "vf_relaxed_ratio"):
            if not 0 < getattr(self, name) <= 1:
                raise CwlocError(f"{name} must be in (0, 1]")
        if min(self.gf_t_local, self.gf_scale, self.gf_alpha, self.gf_gamma) <= 0:
            raise CwlocError("gf_t_local, gf_scale, gf_alpha and gf_gamma must be > 0")
        if not 0 < self.gf_lambda <= 180:
            raise CwlocError("gf_lambda must be in (0, 180] degrees")

    def to_dict(self) -> dict:
        return asdict(self)

    def _check_place(self) -> None:
        if self.place_check not in CHOICES["place_check"]:
            raise CwlocError("place_check must be on or off")
        if not 0 < self.verify_alpha < 1 or not 0 < self.verify_chance < 1:
            raise CwlocError("verify_alpha and verify_chance must be in (0, 1)")
        if min(self.verify_images, self.verify_points, self.max_places) < 1:
            raise CwlocError("verify_images, verify_points and max_places must be ≥ 1")
        if self.verify_radius <= 0 or not 0 < self.verify_angle <= 90:
            raise CwlocError("verify_radius must be > 0 and verify_angle in (0, 90] degrees")

    def _check_p2f(self) -> None:
        if self.model_points not in MODEL_POINTS:
            raise CwlocError(f"model_points must be one of {', '.join(MODEL_POINTS)}")
        if self.pose_solver not in POSE_SOLVERS:
            raise CwlocError(f"pose_solver must be one of {', '.join(POSE_SOLVERS)}")
        if not 0 < self.p2f_ratio <= 1 or self.p2f_omega < 0 or self.p2f_seed_bonus < 0:
            raise CwlocError("p2f_ratio must be in (0, 1], p2f_omega and p2f_seed_bonus ≥ 0")
        if min(self.p2f_matches, self.p2f_give_up, self.p2f_batch) < 1:
            raise CwlocError("p2f_matches, p2f_give_up and p2f_batch must be ≥ 1")


# Presets of the query parameters (the index is left alone: changing it means rebuilding).
# Each is the defaults plus these values; measured in the benchmark (`--only presets`).
PRESETS: dict[str, dict] = {
    "fast": {
        "n_f": 100,
        "n_b": 100,
        "max_clusters": 10,
        "checks": 64,
        "max_features": 4096,
        "max_image_size": 1600,
    },  # fmt: skip
    "default": {},
    "robust": {
        "n_f": 400,
        "n_b": 400,
        "max_clusters": 40,
        "checks": 256,
        "rival_clusters": 4,
        "max_features": 16384,
    },  # fmt: skip
}


PRESET_LABELS = {"fast": "Fast", "default": "Default (paper)", "robust": "Robust"}


def preset(name: str, method: str = "cw") -> LocalizeParams:
    """The preset ``name`` for ``method`` (a preset keeps the method chosen)."""
    if name not in PRESETS:
        raise CwlocError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return LocalizeParams(method=method, **PRESETS[name])


CLIP = "Clip"


@dataclass(frozen=True)
class ClipParams:
    """A clip localized frame by frame (``cwloc.clip``): the frames used, the tracking of the
    previous pose and the smoother."""

    first_frame: int = param(0, "First frame", "Index of the clip's first frame used (0: the "
                             "first)", CLIP)  # fmt: skip
    last_frame: int = param(-1, "Last frame", "Index of the last frame used (-1: the last)", CLIP)
    frame_step: int = param(1, "Frame step", "Use every this many frames", CLIP)
    fps: float = param(
        25.0, "Frame rate", "Frames per second of an image sequence (a movie file's own rate "
        "and timestamps are read from it)", CLIP)  # fmt: skip
    track_radius: float = param(
        30.0, "Tracking radius (px)", "A tracked frame matches the model points the previous "
        "pose predicts within this many pixels of their predicted projection", CLIP)  # fmt: skip
    track_wide_radius: float = param(
        90.0, "Tracking radius, second try (px)", "A tracked frame whose matches within the "
        "tracking radius give too few inliers is matched again within this radius (a turn "
        "that speeds up or slows down: the constant-velocity prediction misses by more; 0: no "
        "second try)", CLIP)  # fmt: skip
    track_scale: float = param(
        0.7, "Tracking image scale", "Tracked frames' SIFT runs on the frame scaled by this "
        "factor, not below 480 px (cheaper; cold frames use the localization's SIFT at full "
        "size)", CLIP)  # fmt: skip
    track_first_octave: int = param(
        0, "Tracking first octave", "SIFT first octave of tracked frames (cold frames use the "
        "localization's SIFT)", CLIP)  # fmt: skip
    max_speed: float = param(
        5.0, "Speed at most", "Model units per second the camera moves at most: a tracked pose "
        "farther from the predicted one is not confirmed", CLIP)  # fmt: skip
    max_turn: float = param(
        360.0, "Turn at most (°/s)", "Degrees per second the camera turns at most: a tracked "
        "pose turned farther from the predicted one is not confirmed", CLIP)  # fmt: skip
    max_accel: float = param(
        30.0, "Acceleration at most", "Model units per second² the camera accelerates at most "
        "(a walking camera's head bob is about 3 m/s²): a frame the smoother rejects whose "
        "centre would need more between its neighbours is interpolated", CLIP)  # fmt: skip
    zoom: bool = param(
        False, "Zooming clip", "The focal length changes during the clip: each frame keeps "
        "its own estimated focal (P4Pf), keyframed as the camera's lens; off: one focal for "
        "the clip, the median of the frames' (frames whose EXIF focals differ always keep "
        "their own)", CLIP)  # fmt: skip
    smooth_window: int = param(
        4, "Smoothing window", "Frames on each side of a frame that the robust smoother fits "
        "its pose to (0: no smoothing)", CLIP)  # fmt: skip

    def __post_init__(self) -> None:
        if self.first_frame < 0 or self.frame_step < 1:
            raise CwlocError("first_frame must be ≥ 0 and frame_step ≥ 1")
        if self.last_frame != -1 and self.last_frame < self.first_frame:
            raise CwlocError("last_frame must be ≥ first_frame (or -1: the last)")
        if min(self.fps, self.track_radius, self.max_speed, self.max_turn, self.max_accel) <= 0:
            raise CwlocError("fps, track_radius, max_speed, max_turn and max_accel must be > 0")
        if not 0 < self.track_scale <= 1:
            raise CwlocError("track_scale must be in (0, 1]")
        if self.track_wide_radius < 0:
            raise CwlocError("track_wide_radius must be ≥ 0 (0: no second try)")
        if self.smooth_window < 0:
            raise CwlocError("smooth_window must be ≥ 0 (0: no smoothing)")

    def to_dict(self) -> dict:
        return asdict(self)
