"""Global forward matching with the k-ratio test (Díaz & Fowlkes Alg. 1, Eq. 2)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cwloc.cw.index import LocIndex
from cwloc.cw.ratio_tests import k_ratio
from cwloc.params import LocalizeParams

# Query features per FLANN call, at least. A call costs 18 µs beside 197 µs per feature
# searched (the 1M-view scene, checks 128), so batches are sized to what the pass rate so far
# says is needed, without a margin: the features searched past the n_f-th passing one are
# wasted (22 per photo on that scene with a 10 % margin and batches of at least 32, 6 now).
_MIN_BATCH = 4
_MIN_RATE = 0.05  # pass rate assumed at least when sizing a batch


@dataclass
class ForwardMatches:
    features: np.ndarray  # (F,) query features that passed the k-ratio test
    views: np.ndarray  # (F, k) their k nearest views, closest first
    dists: np.ndarray  # (F, k) ‖q − v_i‖
    nn_queries: int  # query features searched


def forward_matching(index: LocIndex, desc: np.ndarray, p: LocalizeParams) -> ForwardMatches:
    """Query features in a random order (``seed``), (k+1)-NN in the global index (``checks``
    leaves), k-ratio test (``tau``); keep all k candidates of a passing feature; stop at
    ``n_f`` passing features.

    Searched in batches (one FLANN call each) sized by the pass rate seen so far, so that
    about as many features are searched as one-at-a-time would; the features kept are the
    same as one-at-a-time."""
    k, n_f = min(p.k, len(index.descriptors) - 1), p.n_f
    order = np.random.default_rng(p.seed).permutation(len(desc))
    kept_f, kept_v, kept_d, searched = [], [], [], 0
    passed = 0
    while passed < n_f and searched < len(order):
        rate = passed / searched if searched else 1.0
        size = int(np.ceil((n_f - passed) / max(rate, _MIN_RATE)))
        batch = order[searched : searched + max(_MIN_BATCH, size)]
        searched += len(batch)
        views, d2 = index.flann.knnSearch(desc[batch], k + 1, params={"checks": p.checks})
        dists = np.sqrt(np.maximum(d2, 0))
        ok = k_ratio(dists, p.tau) & (views[:, -1] >= 0)
        kept_f.append(batch[ok])
        kept_v.append(views[ok, :k])
        kept_d.append(dists[ok, :k])
        passed += int(ok.sum())
    features = np.concatenate(kept_f)[:n_f]
    return ForwardMatches(
        features,
        np.concatenate(kept_v)[:n_f].astype(np.int64),
        np.concatenate(kept_d)[:n_f],
        nn_queries=searched,
    )
