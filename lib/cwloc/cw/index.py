"""The offline index (Díaz & Fowlkes Sec. 3.1): global view kd-trees, camera-pose clusters,
each view's nearest neighbour v_NN in its own cluster (for the t-ratio), visibility graph."""

from __future__ import annotations

import functools
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from cwloc import cache
from cwloc.cw.clustering import covisibility, spectral_clusters
from cwloc.cw.repetition import looks_alike, repeated_points
from cwloc.model.camera import Intrinsics
from cwloc.model.reader import ModelPaths, SfmModel, load_model
from cwloc.params import IndexParams
from cwloc.progress import CancelToken, ProgressFn, Stages, check
from cwloc.verify.sanity import model_bounds

log = logging.getLogger(__name__)

# clusters up to this many views get exact v_NN, larger ones FLANN: exact costs O(n) per view
# (555 µs per view in a 21k-view cluster, one thread). The views of one 3D point in a cluster
# are near-duplicates (3.5 per point in the 1M-view scene's clusters), so FLANN searches once
# per point, from its first view, and every view of the point is compared exactly with the
# views of other points that search found. FLANN's hierarchical k-means tree (branching 16,
# 1 iteration) searched per point with 32 checks against per view with 16 (the build until
# this change), in 5 of the 50 clusters of the 1M-view scene, 2500 views compared with exact
# search: 14.8 against 20.1 s CPU per 1M views; v_NN overestimated by 1.5 % against 3.5 % at
# the median (14 % against 17 % at p90), exact for 42 % against 34 % of the views. An
# overestimated v_NN only loosens the t-ratio.
_EXACT_NN_MAX = 4096
_FLANN_KD, _FLANN_KMEANS = 1, 2
_VNN_K = (16, 128)  # neighbours searched for v_NN per point; per view where none was another's
# shares of the build's time (the 1M-view scene, 50 clusters), for the progress bar
_OPEN_STAGES = {"reading model": 10, "building index": 90}
_BUILD_STAGES = {"clustering": 2, "kd-trees": 15, "v_NN per cluster": 30, "repeated structure": 53}
PLACE_RADIUS_FACTOR = 0.25


def csr(keys: np.ndarray, values: np.ndarray, num_keys: int) -> tuple[np.ndarray, np.ndarray]:
    """Group ``values`` by integer ``keys``: returns (values sorted by key, start offsets)."""
    order = np.argsort(keys, kind="stable")
    starts = np.searchsorted(keys[order], np.arange(num_keys + 1))
    return values[order], starts


def distinct_per_point(
    view_point: np.ndarray, value: np.ndarray, num_values: int, num_points: int
) -> tuple[np.ndarray, np.ndarray]:
    """CSR of the distinct ``value`` (int32, sorted) of each point's views."""
    pairs = np.unique(view_point.astype(np.int64) * num_values + value)
    return csr(pairs // num_values, (pairs % num_values).astype(np.int32), num_points)


@dataclass
class LocIndex:
    """Everything a query needs, as arrays; ``flann`` indexes ``descriptors`` (float32)."""

    model: SfmModel
    key: str
    params: IndexParams
    image_cluster: np.ndarray  # (I,) int32
    view_cluster: np.ndarray  # (V,) int32
    view_nn_dist: np.ndarray  # (V,) float32 ‖v − v_NN‖, v_NN of another point in its cluster
    cluster_views: np.ndarray  # CSR values: view ids grouped by cluster
    cluster_start: np.ndarray  # (C+1,)
    point_clusters: np.ndarray  # CSR values: distinct clusters observing each point
    point_cluster_start: np.ndarray  # (P+1,)
    point_images: np.ndarray  # CSR values: images observing each point (visibility graph)
    point_image_start: np.ndarray  # (P+1,)
    point_repeated: np.ndarray  # (P,) bool: on structure repeated at another place
    descriptors: np.ndarray  # (V, 128) float32
    flann: cv2.flann_Index
    place_radius: float  # distance between distinct places (model units), see place_radius()
    build_seconds: float = 0.0
    cache_root: Path | None = None  # the cache it came from: derived entries go there too
    _priority: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def num_clusters(self) -> int:
        return len(self.cluster_start) - 1

    @functools.cached_property
    def cluster_centers(self) -> np.ndarray:
        """(C, 3) mean camera centre of each cluster's images."""
        sums = np.zeros((self.num_clusters, 3))
        np.add.at(sums, self.image_cluster, self.model.centers())
        return sums / np.bincount(self.image_cluster, minlength=self.num_clusters)[:, None]

    @functools.cached_property
    def camera_centers(self) -> np.ndarray:
        """(I, 3) centres of the model's cameras."""
        return self.model.centers()

    @functools.cached_property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The model's robust box (``sanity.model_bounds``), once: a percentile over up to
        100k points cost 4 ms per photo on the 1M-view scene."""
        return model_bounds(self.model.xyz, self.camera_centers)

    @functools.cached_property
    def camera_axes(self) -> np.ndarray:
        """(I, 3) viewing directions (optical axes, world frame) of the model's cameras."""
        return self.model.cam_from_world[:, 2, :3].copy()

    @functools.cached_property
    def image_views(self) -> tuple[np.ndarray, np.ndarray]:
        """CSR (view ids grouped by image, start offsets)."""
        m = self.model
        return csr(m.view_image, np.arange(m.num_views), m.num_images)

    def cache_entry(self, kind: str, key: str) -> Path | None:
        """The folder of a derived cache entry (K-covers, VF cones …) beside the index's own,
        so every entry honours the user's cache folder; None for an index built in memory."""
        if not self.key or self.cache_root is None:
            return None
        return cache.entry_dir(self.cache_root, kind, key)

    def views_of_cluster(self, c: int) -> np.ndarray:
        return self.cluster_views[self.cluster_start[c] : self.cluster_start[c + 1]]

    def views_by_priority(self, c: int, repeated_first: bool = False) -> np.ndarray:
        """The views of cluster ``c``, those of points seen by more images first (their degree
        in the visibility graph, the priority of Li et al.), ties in view order; with
        ``repeated_first``, the views of repeated structure before the others. The same for
        every query, so sorted once per cluster (sorting a cluster's ~20k views on every visit
        cost ~2 ms of back matching's visits on the 1M-view scene)."""
        key = (c, repeated_first)
        if key not in self._priority:
            views = self.views_of_cluster(c)
            points = self.model.view_point[views]
            degree = self.point_image_start[points + 1] - self.point_image_start[points]
            if repeated_first:
                order = np.lexsort((-degree, ~self.point_repeated[points]))
            else:
                order = np.argsort(-degree, kind="stable")
            self._priority[key] = views[order]
        return self._priority[key]

    def clusters_of_point(self, p: int) -> np.ndarray:
        return self.point_clusters[self.point_cluster_start[p] : self.point_cluster_start[p + 1]]


def place_radius(model: SfmModel) -> float:
    """Scale-aware distance between distinct places: a quarter of the median distance from
    a model camera to the points it sees."""
    depth = np.linalg.norm(model.xyz[model.view_point] - model.centers()[model.view_image], axis=1)
    return PLACE_RADIUS_FACTOR * float(np.median(depth))


def build_index(
    model: SfmModel,
    params: IndexParams,
    key: str = "",
    progress: ProgressFn | None = None,
    cancel: CancelToken | None = None,
) -> LocIndex:
    start = time.perf_counter()
    stages = Stages(progress, _BUILD_STAGES, log)
    num_clusters = model.num_images if params.clusters == 0 else params.clusters
    stages.stage("clustering")
    s = covisibility(model.view_point, model.view_image, model.num_images)
    image_cluster = spectral_clusters(s, num_clusters, params.cluster_seed)
    view_cluster = image_cluster[model.view_image]
    check(cancel)
    stages.stage("kd-trees")
    desc = model.descriptors.astype(np.float32)
    cv2.setRNGSeed(params.cluster_seed)  # FLANN's randomized trees draw from OpenCV's RNG
    flann = cv2.flann_Index(desc, {"algorithm": _FLANN_KD, "trees": params.trees})
    check(cancel)
    nn = nearest_other_point(desc, model.view_point, view_cluster, params,
                             stages.stage("v_NN per cluster"), cancel)  # fmt: skip
    c = int(image_cluster.max()) + 1
    views = np.arange(model.num_views)
    cluster_views, cluster_start = csr(view_cluster, views, c)
    point_clusters, pc_start = distinct_per_point(model.view_point, view_cluster, c,
                                                  model.num_points)  # fmt: skip
    point_images, pi_start = distinct_per_point(model.view_point, model.view_image,
                                                model.num_images, model.num_points)  # fmt: skip
    check(cancel)
    repeated_progress = stages.stage("repeated structure")
    first_view = csr(model.view_point, views, model.num_points)
    first_view = first_view[0][first_view[1][:-1]]
    radius = place_radius(model)
    cv2.setRNGSeed(params.cluster_seed)  # its 3D tree: flags independent of the v_NN search
    alike = looks_alike(flann, desc, model.view_point, first_view, model.xyz, radius,
                        params.nn_checks, repeated_progress)  # fmt: skip
    repeated = repeated_points(*alike, model.xyz, radius)
    repeated_progress("repeated structure", 1.0)
    index = LocIndex(
        model, key, params, image_cluster, view_cluster, nn, cluster_views, cluster_start,
        point_clusters, pc_start, point_images, pi_start, repeated, desc, flann, radius,
        build_seconds=time.perf_counter() - start,
    )  # fmt: skip
    log.info("index built in %.1f s: %d views, %d clusters", index.build_seconds, len(desc), c)
    return index


def nearest_other_point(
    desc: np.ndarray,
    view_point: np.ndarray,
    view_cluster: np.ndarray,
    params: IndexParams,
    progress: ProgressFn | None = None,
    cancel: CancelToken | None = None,
) -> np.ndarray:
    """For each view, the distance to its nearest view of another 3D point in its cluster
    (the v_NN of the t-ratio); inf when the cluster holds no other point."""
    out = np.full(len(desc), np.inf, dtype=np.float32)
    num = int(view_cluster.max()) + 1
    members, starts = csr(view_cluster, np.arange(len(desc)), num)
    for c in range(num):
        check(cancel)
        ids = members[starts[c] : starts[c + 1]]
        if len(ids) > _EXACT_NN_MAX:
            out[ids] = _approx_other_nn(desc[ids], view_point[ids], params)
        else:
            out[ids] = exact_nearest(desc[ids], desc[ids], view_point[ids], view_point[ids])[0]
        if progress is not None:
            progress(f"{c + 1}/{num} clusters", (c + 1) / num)
    return out


def exact_nearest(
    q: np.ndarray,
    db: np.ndarray,
    db_point: np.ndarray,
    exclude: np.ndarray | None = None,
    block: int = 2048,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact nearest ``db`` row of each ``q`` row, skipping rows of point ``exclude[i]``:
    (distance, row index); inf distance when every row is excluded."""
    dist = np.empty(len(q), dtype=np.float64)
    arg = np.empty(len(q), dtype=np.int64)
    db_sq = np.einsum("ij,ij->i", db, db)
    for s in range(0, len(q), block):
        qb = q[s : s + block]
        d2 = db_sq[None, :] - 2.0 * (qb @ db.T) + np.einsum("ij,ij->i", qb, qb)[:, None]
        if exclude is not None:
            d2[exclude[s : s + block, None] == db_point[None, :]] = np.inf
        arg[s : s + block] = d2.argmin(1)
        dist[s : s + block] = np.sqrt(np.maximum(d2[np.arange(len(qb)), arg[s : s + block]], 0))
    return dist, arg


def _approx_other_nn(desc: np.ndarray, point: np.ndarray, params: IndexParams) -> np.ndarray:
    tree = {"algorithm": _FLANN_KMEANS, "branching": params.vnn_branching,
            "iterations": params.vnn_iterations}  # fmt: skip
    if params.vnn_branching == 0:  # randomized kd-trees instead (the index's until issue 13)
        tree = {"algorithm": _FLANN_KD, "trees": params.trees}
    flann = cv2.flann_Index(desc, tree)
    search = {"checks": params.vnn_checks}
    order = np.argsort(point, kind="stable")
    first = np.r_[True, point[order][1:] != point[order][:-1]]
    row = np.empty(len(desc), dtype=np.int64)
    row[order] = np.cumsum(first) - 1  # each view's point, as a row of the per-point search
    found, _ = flann.knnSearch(desc[order[first]], min(_VNN_K[0], len(desc)), params=search)
    out = _nearest_of_others(desc, point, found, row)
    todo = np.flatnonzero(np.isinf(out))
    if len(todo):
        idx, d2 = flann.knnSearch(desc[todo], min(_VNN_K[1], len(desc)), params=search)
        other = point[idx] != point[todo, None]
        hit = other.any(1)
        out[todo[hit]] = np.sqrt(d2[hit, other.argmax(1)[hit]])
    return out


def _nearest_of_others(
    desc: np.ndarray, point: np.ndarray, found: np.ndarray, row: np.ndarray, block: int = 1024
) -> np.ndarray:
    """Each view's exact distance to the nearest of ``found[row[view]]`` (views) of another
    point than its own; inf when there is none. Blocks small enough to stay in cache."""
    sq = np.einsum("ij,ij->i", desc, desc)
    out = np.empty(len(desc), dtype=np.float32)
    for s in range(0, len(desc), block):
        q = slice(s, s + block)
        c = found[row[q]]
        d2 = sq[q, None] + sq[c] - 2.0 * np.einsum("ij,ikj->ik", desc[q], desc[c])
        d2[(c < 0) | (point[c] == point[q, None])] = np.inf
        out[q] = np.sqrt(np.maximum(d2.min(1), 0))
    return out


# --- cache -----------------------------------------------------------------------------

_ARRAYS = (
    "image_cluster", "view_cluster", "view_nn_dist", "cluster_views", "cluster_start",
    "point_clusters", "point_cluster_start", "point_images", "point_image_start",
    "point_repeated",
)  # fmt: skip
_MODEL_ARRAYS = (
    "image_ids", "cam_from_world", "point_ids", "xyz", "rgb",
    "view_point", "view_image", "view_xy", "descriptors",
)  # fmt: skip


def open_index(
    paths: ModelPaths,
    params: IndexParams = IndexParams(),
    cache_dir: Path | None = None,
    progress: ProgressFn | None = None,
    cancel: CancelToken | None = None,
) -> LocIndex:
    """Load the index from the cache, or build and cache it when absent or stale."""
    root = cache.cache_root(cache_dir)
    key = paths.content_key(root, params.key())
    folder = cache.entry_dir(root, "index", key)
    index = cache.load_entry(folder, lambda f: _read_index(f, paths, params, key))
    if index is not None:
        log.info("index loaded from cache %s", folder)
        index.cache_root = root
        return index
    stages = Stages(progress, _OPEN_STAGES, log)
    model = load_model(paths, stages.stage("reading model"), cancel)
    index = build_index(model, params, key, stages.stage("building index"), cancel)
    index.cache_root = root
    meta = {"key": key, "sparse": str(paths.sparse), "database": str(paths.database)}
    cache.store_entry(folder, lambda f: _write_index(index, f), meta)
    return index


def _write_index(index: LocIndex, folder: Path) -> None:
    m = index.model
    arrays = {name: getattr(index, name) for name in _ARRAYS}
    arrays |= {f"model_{name}": getattr(m, name) for name in _MODEL_ARRAYS}
    np.savez(folder / "arrays.npz", **arrays)
    cameras = [c.to_dict() for c in m.image_cameras]
    info = {"image_names": m.image_names, "cameras": cameras,
            "build_seconds": index.build_seconds, "place_radius": index.place_radius}  # fmt: skip
    (folder / "model.json").write_text(json.dumps(info))
    index.flann.save(str(folder / "flann.idx"))


def _read_index(folder: Path, paths: ModelPaths, params: IndexParams, key: str) -> LocIndex:
    with np.load(folder / "arrays.npz", allow_pickle=False) as z:
        arrays = {name: z[name] for name in z.files}
    info = json.loads((folder / "model.json").read_text())
    model = SfmModel(
        image_names=info["image_names"],
        image_cameras=[Intrinsics.from_dict(c) for c in info["cameras"]],
        paths=paths,
        **{name: arrays.pop(f"model_{name}") for name in _MODEL_ARRAYS},
    )  # fmt: skip
    desc = model.descriptors.astype(np.float32)
    flann = cv2.flann_Index()
    if not flann.load(desc, str(folder / "flann.idx")):
        raise ValueError("FLANN index did not load")
    return LocIndex(
        model, key, params, descriptors=desc, flann=flann, place_radius=info["place_radius"],
        build_seconds=info["build_seconds"], **arrays,
    )  # fmt: skip
