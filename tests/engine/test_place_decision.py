"""The place check's decision between twins (``verify/places.py``): which unique points the
other place explains as its copy of a reused facade (``twin_explained``), and ``decide`` on
evidence where the decided place's unique support is, or is not, such a copy."""

from types import SimpleNamespace

import numpy as np

from cwloc.verify.guided import Evidence, Prediction, Support, log10_binom_sf
from cwloc.verify.places import decide, twin_explained

SHIFT = np.array([50.0, 0.0, 0.0])  # place B: place A's facade moved 50 m down the street


def _pose(center: np.ndarray) -> np.ndarray:
    """cam_from_world of a camera at ``center`` looking along +y."""
    rot = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # camera z = world +y
    return np.hstack([rot, (-rot @ center)[:, None]])


def _street():
    """Place A: a facade of repeated points on y = 0, x ∈ [0, 4], with a strip the flag missed
    (x ∈ [1, 2], z ≥ 2.5) and a unique neighbour building (x ∈ [6, 8]). Place B: the same
    facade at x + 50, no strip in the model, and another unique neighbour there."""
    rng = np.random.default_rng(0)
    facade = np.c_[rng.uniform(0, 4, 300), np.zeros(300), rng.uniform(0, 4, 300)]
    strip = facade[(facade[:, 0] > 1) & (facade[:, 0] < 2) & (facade[:, 2] > 2.5)]
    facade = facade[~np.isin(facade, strip).all(1)]
    neighbour_a = np.c_[rng.uniform(6, 8, 60), np.zeros(60), rng.uniform(0, 4, 60)]
    neighbour_b = np.c_[rng.uniform(6, 8, 60), np.zeros(60), rng.uniform(0, 4, 60)] + SHIFT
    parts = [facade, strip, neighbour_a, facade + SHIFT, neighbour_b]
    xyz = np.concatenate(parts)
    kind = np.concatenate([np.full(len(x), k) for k, x in enumerate(parts)])
    index = SimpleNamespace(model=SimpleNamespace(xyz=xyz), point_repeated=np.isin(kind, (0, 3)),
                            place_radius=4.0)  # fmt: skip
    return index, kind


def _prediction(points: np.ndarray) -> Prediction:
    return Prediction(points, points, np.zeros((len(points), 2)))


def test_the_twin_explains_the_strip_of_its_facade_but_not_the_neighbour():
    index, kind = _street()
    at_a = SimpleNamespace(pose=SimpleNamespace(cam_from_world=_pose(np.array([2.0, -10, 2]))))
    at_b = SimpleNamespace(pose=SimpleNamespace(cam_from_world=_pose(np.array([52.0, -10, 2]))))
    seen_a = np.flatnonzero(np.isin(kind, (0, 1, 2)))
    seen_b = np.flatnonzero(np.isin(kind, (3, 4)))
    explained = twin_explained(index, at_a, at_b, _prediction(seen_a), _prediction(seen_b))
    strip, neighbour = np.flatnonzero(kind == 1), np.flatnonzero(kind == 2)
    assert len(strip) > 10
    assert np.isin(strip, explained).mean() > 0.9  # amid B's copy of the facade
    assert not np.isin(neighbour, explained).any()  # amid B's own, other, neighbour
    # B predicting nothing there (its model empty around the strip's copy): nothing explained
    empty = twin_explained(index, at_a, at_b, _prediction(seen_a), _prediction(seen_b[:0]))
    assert len(empty) == 0


def _support(found: int, predicted: int, chance: float = 0.02) -> Support:
    expected = chance * predicted
    return Support(predicted, found, found, expected,
                   log10_binom_sf(found, predicted, chance), predicted, found)  # fmt: skip


class _Hypothesis:
    """What ``decide`` reads of a ``places.Candidate`` (hashable by identity, like it)."""

    def __init__(self, unique: Support, repeated: Support, all_left_out: Support):
        self.evidence = Evidence(unique, repeated)
        self.guided_evidence = Evidence(all_left_out, repeated)
        self.against, self.verdict, self.log10_ruled_out = {}, "", 0.0


def test_support_the_twin_explains_as_its_copy_does_not_rule_it_out():
    """A decided place with 20 of 40 unique points found (held out; 4 of 20 with all its
    inliers left out) and a twin predicting 2 unique points: the twin is ruled out when
    the decided place's support is its own, and stays a candidate when the twin explains
    most of it as its copy of the facade (``Candidate.against``)."""
    level = -5.0
    facade = _support(60, 100)
    for explained, status in ((False, "localized"), (True, "ambiguous")):
        top = _Hypothesis(_support(20, 40), facade, _support(4, 20))
        twin = _Hypothesis(_support(0, 2), facade, _support(0, 2))
        top.against[twin] = Evidence(_support(1, 8), facade) if explained else top.evidence
        twin.against[top] = twin.evidence
        verdict = decide([top, twin], level)
        assert verdict.status == status
        assert verdict.candidates[0] is top
        assert (twin.verdict == "ruled out") is (not explained)
