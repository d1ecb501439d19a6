"""The copy test of ``cw/repetition.py`` on constructed point sets: a neighbourhood whose
look-alikes stand congruent at another place is copied; one whose look-alikes lie scattered
over the model (generic parts: brick, window frames) is not, nor the same parts arranged at
another scale."""

import numpy as np

from cwloc.cw import repetition

RADIUS = 4.0  # the place radius of the constructed model


def _facade(rng, n, origin):
    """n points on a 12 × 8 m facade (the plane x = origin[0])."""
    return origin + np.c_[np.zeros(n), rng.uniform(0, 12, n), rng.uniform(0, 8, n)]


def _links(n, targets):
    out = np.full((n, repetition.COPY_CANDIDATES), -1, np.int64)
    out[:, 0] = targets
    return out


def test_a_rigid_copy_is_copied_and_scattered_look_alikes_are_not():
    rng = np.random.default_rng(0)
    n = 400
    here = _facade(rng, n, np.array([0.0, 0.0, 0.0]))
    # the copy: the same facade turned 180° about the vertical, across a 20 m street
    turn = np.diag([-1.0, -1.0, 1.0])
    there = here @ turn.T + [20.0, 12.0, 0.0] + rng.normal(0, 0.01, (n, 3))
    scattered = _facade(rng, n, np.array([40.0, 0.0, 0.0]))  # look-alikes at random spots
    xyz = np.r_[here, there, scattered]
    ids = np.arange(n)
    copy = np.r_[_links(n, n + ids), _links(n, ids), np.full((n, 4), -1)]
    copied = repetition.copied(xyz, copy, RADIUS)
    assert copied[:n].mean() > 0.9 and copied[n : 2 * n].mean() > 0.9
    generic = np.r_[_links(n, 2 * n + rng.permutation(n)), np.full((2 * n, 4), -1)]
    assert repetition.copied(xyz, generic, RADIUS)[:n].mean() < 0.05


def test_a_similar_arrangement_that_does_not_keep_distances_is_not_copied():
    """The same parts arranged at another scale (a facade's look-alikes on a facade half
    again as large): distances change by half, no triangle is congruent. (A map that keeps
    one direction, a stretch along the street only, keeps the distances of points above one
    another: such near-degenerate triangles still pass, so the test tells copies from
    scattered look-alikes, not from every non-rigid arrangement; see cw/repetition.py.)"""
    rng = np.random.default_rng(1)
    n = 400
    here = _facade(rng, n, np.array([0.0, 0.0, 0.0]))
    larger = here * [1.0, 1.5, 1.5] + [0.0, 40.0, 0.0]
    xyz = np.r_[here, larger]
    links = np.r_[_links(n, n + np.arange(n)), np.full((n, 4), -1)]
    assert repetition.copied(xyz, links, RADIUS)[:n].mean() < 0.05
