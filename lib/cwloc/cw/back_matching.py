"""Prioritized back matching by cluster votes (Díaz & Fowlkes Alg. 3), and the rival-place
clusters that are back-matched on top of it so RANSAC can weigh distinct places."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from cwloc.cw.index import LocIndex
from cwloc.cw.ratio_tests import one_ratio
from cwloc.nn import best_per, gather, query_tree, unique_pairs
from cwloc.params import LocalizeParams

CHUNK = 256  # views back-matched per FLANN call when a match budget applies
RIVAL_GIVE_UP = 10  # views of a rival cluster searched per match needed, at most


@dataclass
class BackMatches:
    """2D–3D matches, unique per (feature, point); one feature may match points of several
    clusters (a repeated facade seen from two places) and RANSAC decides between them."""

    feature: np.ndarray
    point: np.ndarray
    distance: np.ndarray
    visited: list[int] = field(default_factory=list)  # clusters in the order visited
    votes: np.ndarray = field(default_factory=lambda: np.zeros(0))  # final votes per cluster
    nn_queries: int = 0
    rivals: list[int] = field(default_factory=list)  # the rival-place clusters among visited

    @property
    def num_features(self) -> int:
        return len(np.unique(self.feature))


def match_cluster(
    index: LocIndex, tree: cv2.flann_Index, c: int, p: LocalizeParams,
    needed: int | None = None, matched: np.ndarray | None = None, rival: bool = False,
):  # fmt: skip
    """Back-match the views of cluster ``c`` to the query features with the 1-ratio test:
    (feature, point, distance), the closest per feature and per point; views searched.

    Views go in order of their point's degree in the visibility graph (points seen by many
    images first, the priority of Li et al.), ``CHUNK`` at a time; with ``needed``, the
    search stops once that many features not yet in ``matched`` have matched (Alg. 3's
    N_B, counted as the matches come rather than after the whole cluster). A ``rival``
    cluster (another place, see :func:`back_matching`) is searched for look-alikes: views
    of repeated structure first, and given up after ``RIVAL_GIVE_UP`` views per needed
    match."""
    views = index.views_by_priority(c, repeated_first=rival)
    if rival and needed is not None:
        views = views[: RIVAL_GIVE_UP * needed]
    fs, ps, ds, searched = [], [], [], 0
    new = np.zeros(0, np.int64)
    while searched < len(views) and (needed is None or len(new) < needed):
        chunk = views[searched : searched + (len(views) if needed is None else CHUNK)]
        searched += len(chunk)
        idx, d2 = tree.knnSearch(index.descriptors[chunk], 2, params={"checks": p.back_checks})
        dist = np.sqrt(np.maximum(d2, 0))
        ok = one_ratio(dist[:, 0], dist[:, 1], p.tau) & (idx[:, 1] >= 0)
        fs.append(idx[ok, 0].astype(np.int64))
        ps.append(index.model.view_point[chunk[ok]].astype(np.int64))
        ds.append(dist[ok, 0])
        if needed is not None:
            new = np.unique(np.concatenate(fs))
            new = new if matched is None else new[~matched[new]]
    if not fs:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), 0
    f, p, d = best_per(np.concatenate(fs), np.concatenate(ps), np.concatenate(ds))
    return f, p, d, searched


def back_matching(
    index: LocIndex, desc: np.ndarray, votes: np.ndarray, p: LocalizeParams
) -> BackMatches:
    """Alg. 3: visit the most voted unvisited cluster; back-match its views to a kd-tree of
    the query features (``back_trees`` trees, ``back_checks`` leaves) with the 1-ratio test
    (``tau``); a cluster returning ≥ ``min_cluster_matches`` votes for the other clusters
    that observe its matched points. Stop at ``n_b`` matched features or ``max_clusters``.

    Then back-match up to ``rival_clusters`` more, ``n_b`` features each: the clusters with
    the most forward votes whose cameras are farther than the index's place radius from
    every visited cluster (other places the photo may show, e.g. a reused facade; forward
    votes, because the back-matching votes only reinforce the place visited), so RANSAC
    weighs both places."""
    num_features = len(desc)
    forward_votes = votes
    votes = votes.astype(np.float64).copy()
    visited: list[int] = []
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    matched = np.zeros(max(num_features, 1), dtype=bool)
    nn_queries = 0
    if num_features < 2:
        return BackMatches(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    tree = query_tree(desc, p.seed, p.back_trees)

    def visit(c: int, needed: int, mask: np.ndarray | None, rival: bool = False) -> np.ndarray:
        nonlocal nn_queries
        visited.append(c)
        f, pt, d, searched = match_cluster(index, tree, c, p, needed, mask, rival)
        nn_queries += searched
        parts.append((f, pt, d))
        matched[f] = True
        return pt if len(f) >= p.min_cluster_matches else np.zeros(0, np.int64)

    while len(visited) < p.max_clusters and matched.sum() < p.n_b:
        open_votes = votes.copy()
        open_votes[visited] = -1
        c = int(np.argmax(open_votes))
        if open_votes[c] <= 0:
            break
        points = visit(c, p.n_b - int(matched.sum()), matched)
        clusters, _ = gather(index.point_clusters, index.point_cluster_start, points)
        np.add.at(votes, clusters[~np.isin(clusters, visited)], 1.0)
    rivals = rival_places(index, forward_votes, visited, p.rival_clusters)
    for c in rivals:
        visit(c, p.n_b, None, rival=True)
    if parts:
        f, pt, d = unique_pairs(*(np.concatenate(a) for a in zip(*parts, strict=True)))
    else:
        f, pt, d = np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    return BackMatches(f, pt, d, visited, votes, nn_queries, rivals)


def rival_places(index: LocIndex, votes: np.ndarray, visited: list[int], count: int) -> list[int]:
    """Up to ``count`` most voted clusters, each farther than the place radius from the
    visited clusters and from each other."""
    if count <= 0 or not visited:
        return []
    centers = index.cluster_centers
    taken = list(visited)
    chosen: list[int] = []
    for c in np.argsort(-votes, kind="stable"):
        if len(chosen) >= count or votes[c] <= 0:
            break
        if c in taken:
            continue
        if np.linalg.norm(centers[taken] - centers[c], axis=1).min() > index.place_radius:
            chosen.append(int(c))
            taken.append(int(c))
    return chosen
