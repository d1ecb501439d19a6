"""Nearest-neighbour search and match bookkeeping shared by every matcher (Díaz & Fowlkes,
Li et al., Cheng et al.): the query photo's kd-tree, CSR gathers, one match per feature/point,
row norms, 3D grid neighbourhoods."""

from __future__ import annotations

import cv2
import numpy as np


def query_tree(desc: np.ndarray, seed: int, trees: int = 4) -> cv2.flann_Index:
    """The kd-tree over the query photo's features that model views are matched against."""
    cv2.setRNGSeed(seed)  # reproducible randomized trees
    return cv2.flann_Index(desc, {"algorithm": 1, "trees": trees})


def row_norms(a: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(a, axis=-1)`` bit for bit (the same squares summed in the same order)
    for a short last axis (2-D or 3-D vectors), 5× faster: numpy reduces a length-3 axis
    element by element."""
    s = a[..., 0] * a[..., 0]
    for i in range(1, a.shape[-1]):
        s += a[..., i] * a[..., i]
    return np.sqrt(s, out=s)


def gather(
    values: np.ndarray, starts: np.ndarray, keys: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """CSR lookup for many keys: (concatenated values, owning position into ``keys``)."""
    lo, hi = starts[keys], starts[keys + 1]
    lengths = hi - lo
    owner = np.repeat(np.arange(len(keys)), lengths)
    offsets = np.arange(len(owner)) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    return values[np.repeat(lo, lengths) + offsets], owner


def best_per(feature: np.ndarray, point: np.ndarray, distance: np.ndarray):
    """Keep the closest match of each query feature, then of each point."""
    order = np.argsort(distance, kind="stable")
    feature, point, distance = feature[order], point[order], distance[order]
    _, first = np.unique(feature, return_index=True)
    feature, point, distance = feature[first], point[first], distance[first]
    _, first = np.unique(point, return_index=True)
    return feature[first], point[first], distance[first]


def unique_pairs(feature: np.ndarray, point: np.ndarray, distance: np.ndarray):
    """One entry per (feature, point) pair, the closest."""
    order = np.lexsort((distance, point, feature))
    feature, point, distance = feature[order], point[order], distance[order]
    first = np.r_[True, (feature[1:] != feature[:-1]) | (point[1:] != point[:-1])]
    first = first[: len(feature)]  # no pairs: no first entry either
    return feature[first], point[first], distance[first]


def grid_counts(
    xyz: np.ndarray, weights: np.ndarray, at: np.ndarray, side: float
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(points, their summed ``weights``) among ``xyz`` in the 3 × 3 × 3 grid cells of side
    ``side`` around each position of ``at``: one sort of int64 cell keys (coordinates stay far
    below 2^20 cells)."""
    scale = np.array([1 << 42, 1 << 21, 1])
    cells = np.floor(xyz / side).astype(np.int64) @ scale
    flat, inverse = np.unique(cells, return_inverse=True)  # sorted cell keys
    total = np.bincount(inverse, minlength=len(flat))
    weighted = np.bincount(inverse, weights, minlength=len(flat))
    base = np.floor(at / side).astype(np.int64) @ scale
    offsets = np.stack(np.meshgrid(*[(-1, 0, 1)] * 3), -1).reshape(-1, 3) @ scale
    want = base[:, None] + offsets  # (n, 27) the cells around each position
    if not len(flat):
        return np.zeros(len(at), np.int64), np.zeros(len(at))
    cell = np.clip(np.searchsorted(flat, want), 0, len(flat) - 1)
    hit = flat[cell] == want
    return np.where(hit, total[cell], 0).sum(1), np.where(hit, weighted[cell], 0).sum(1)
