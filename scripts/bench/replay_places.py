"""Replay the place check's decision (``places.decide``) on recorded evidence (issue 11).

The guided matching is the costly part of the place check; the decision between the
verified hypotheses is a function of their evidence alone. ``record`` runs every method on
the realistic streets and keeps, per photo, each hypothesis' evidence and whether its pose
is right (by the generator's truth); ``replay`` runs ``places.decide`` on the records and
counts what the benchmark's realistic tables count (context correct, no-context photos
ambiguous with the true place a candidate, wrong poses, negatives localized). Replaying the
engine's own decision reproduces the recorded statuses (``--check``), so a change of the
decision can be measured on all seeds and methods in a second, then run whole by
``scripts/dev bench --only realistic realistic_heldout``.

    PYTHONPATH=scripts .venv/bin/python -m bench.replay_places record --seeds 0 1 2 3 4
    PYTHONPATH=scripts .venv/bin/python -m bench.replay_places replay --seeds 0 1 2 3 4 --check

The sanity checks after the decision (``verify/sanity.py``) are not replayed: a photo they
turned to ``not_localized`` is counted as recorded (``Photo.sanity``)."""

from __future__ import annotations

import argparse
import collections
import logging
import pickle
from dataclasses import dataclass, field, replace

import cwloc.localizer as localizer_module
from cwloc.localizer import Localizer
from cwloc.model.camera import read_intrinsics_file
from cwloc.params import LocalizeParams
from cwloc.verify import places
from cwloc.verify.guided import Evidence
from cwloc_scenes.street import street_scene

from .data import BENCH_CACHE, SCENES
from .realistic import BENCH_STREET, INDEX_CACHE, _mat, _right

log = logging.getLogger(__name__)
RECORDS = BENCH_CACHE / "replay"
METHODS = ("cw", "global", "p2f", "vfgf")


@dataclass(eq=False)
class Hypothesis:
    """What ``places.decide`` reads of a hypothesis, and the truth about its pose."""

    evidence: Evidence
    guided_evidence: Evidence
    num_inliers: int
    right: bool  # its pose within the benchmark's tolerance of the photo's true pose
    against: dict = field(default_factory=dict)  # other Hypothesis → evidence (Candidate's)
    log10_ruled_out: float = 0.0
    verdict: str = ""


@dataclass
class Photo:
    seed: int
    method: str
    name: str
    kind: str  # context | no_context | negative
    level: float
    hypotheses: list[Hypothesis] = field(default_factory=list)
    status: str = ""  # the engine's verdict, before the sanity checks
    sanity: bool = False  # a verdict the sanity checks turned to not_localized


def record(seed: int, methods: list[str]) -> list[Photo]:
    scene = street_scene(replace(BENCH_STREET, seed=seed), SCENES)
    loc = Localizer.open(scene.root, cache_dir=INDEX_CACHE)
    intr = read_intrinsics_file(scene.intrinsics_file)
    seen = {}
    original = localizer_module.verify_place

    def wrapped(*args, **kwargs):
        seen["verdict"] = original(*args, **kwargs)
        return seen["verdict"]

    localizer_module.verify_place = wrapped
    out = []
    try:
        for method in methods:
            for ph in scene.photos + scene.negatives:
                seen.pop("verdict", None)
                res = loc.localize(scene.path(ph), LocalizeParams(method=method), intr[ph.name])
                rec = Photo(seed, method, ph.name, ph.kind, 0.0)
                v = seen.get("verdict")
                if v is None:  # no place check: too few inliers
                    rec.status = "no check"
                    out.append(rec)
                    continue
                rec.level, rec.status = v.level, v.status
                rec.sanity = v.status != "not_localized" and res.status == "not_localized"
                hyps = v.candidates + v.rejected
                for h in hyps:
                    right = ph.kind != "negative" and _right(h.pose.cam_from_world, _mat(ph.pose))
                    rec.hypotheses.append(Hypothesis(h.evidence, h.guided_evidence,
                                                     h.num_inliers, right))  # fmt: skip
                mine = dict(zip(hyps, rec.hypotheses, strict=True))
                for h, r in mine.items():
                    r.against = {mine[o]: e for o, e in h.against.items()}
                out.append(rec)
            log.info("seed %d %s recorded", seed, method)
    finally:
        localizer_module.verify_place = original
    return out


def outcome(ph: Photo, status: str, kept: list[Hypothesis]) -> str:
    """The benchmark's class of a photo's result (``bench.realistic``)."""
    if ph.sanity or status in ("no check", "not_localized"):
        return "not localized"
    if status == "localized":
        if ph.kind == "negative":
            return "NEGATIVE LOCALIZED"
        return ("correct" if ph.kind == "context" else "localized right") if kept[0].right \
            else "WRONG"  # fmt: skip
    if ph.kind == "negative":
        return "negative ambiguous"
    return (
        "ambiguous, true a candidate" if any(h.right for h in kept) else "ambiguous, true missing"
    )


def replay(photos: list[Photo], decide=places.decide, check: bool = False) -> dict:
    table: dict = collections.defaultdict(collections.Counter)
    for ph in photos:
        if ph.status == "no check":
            status, kept = ph.status, []
        else:
            for h in ph.hypotheses:
                h.verdict, h.log10_ruled_out = "", 0.0
            v = decide(ph.hypotheses, ph.level)
            status, kept = v.status, v.candidates
            if check and status != ph.status:
                log.warning("%d %s %s: replayed %s, recorded %s", ph.seed, ph.method, ph.name,
                            status, ph.status)  # fmt: skip
        table[(ph.method, ph.seed)][(ph.kind, outcome(ph, status, kept))] += 1
    return table


def summary(table: dict) -> str:
    lines = []
    for method in METHODS:
        seeds = sorted(s for m, s in table if m == method)
        if not seeds:
            continue
        ctx, nc, wrong, neg, correct = [], [], 0, 0, 0
        for s in seeds:
            t = table[(method, s)]
            n_ctx = sum(v for (k, _), v in t.items() if k == "context")
            n_nc = sum(v for (k, _), v in t.items() if k == "no_context")
            correct += t[("context", "correct")]
            ctx.append(t[("context", "correct")] / max(n_ctx, 1))
            nc.append(t[("no_context", "ambiguous, true a candidate")] / max(n_nc, 1))
            wrong += sum(v for (_, o), v in t.items() if o == "WRONG")
            neg += t[("negative", "NEGATIVE LOCALIZED")]
        lines.append(f"{method:7s} context correct {' '.join(f'{100 * c:3.0f}' for c in ctx)}"
                     f" (sum {correct})"
                     f" | no context {' '.join(f'{100 * c:3.0f}' for c in nc)}"
                     f" | wrong {wrong} | negatives {neg}")  # fmt: skip
    return "\n".join(lines)


class _Unpickler(pickle.Unpickler):
    """Records written by ``python -m bench.replay_places`` name this module ``__main__``."""

    def find_class(self, module: str, name: str):
        return super().find_class(__name__ if module == "__main__" else module, name)


def load(seeds: list[int], methods: list[str]) -> list[Photo]:
    out = []
    for s in seeds:
        for m in methods:
            with open(RECORDS / f"{s}-{m}.pkl", "rb") as f:
                out += _Unpickler(f).load()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("action", choices=("record", "replay"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--methods", nargs="+", default=list(METHODS))
    ap.add_argument("--check", action="store_true", help="warn where a replay differs")
    a = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("cwloc").setLevel(logging.WARNING)
    if a.action == "record":
        RECORDS.mkdir(parents=True, exist_ok=True)
        for s in a.seeds:
            for m in a.methods:
                (RECORDS / f"{s}-{m}.pkl").write_bytes(pickle.dumps(record(s, [m])))
        return
    print(summary(replay(load(a.seeds, a.methods), check=a.check)))


if __name__ == "__main__":
    main()
