"""Per-photo diagnosis of the place check on the realistic streets (issue 11): why each
context photo comes back ambiguous. Branch (a): no place *decided* (its unique support not
beyond the level α / 2H, or it fails ``explains_its_unique``); branch (b): a place decided
but another not ruled out. Per hypothesis: unique found / predicted, its log10 p, the
unique points among its RANSAC inliers (left out of the evidence), and log10 p had those
inliers counted too (the bound a held-out verification could reach).

    PYTHONPATH=scripts .venv/bin/python -m bench.diag_places --seeds 0 1 2 3 4

``--kind no_context``: for each photo of a reused facade alone, per place of its design
(the truth's twin poses), the hypothesis made within the place radius (best pose, rival or
look-alikes) and its verdict; or why none was made: no place check (the method's pose
had too few inliers), too few look-alike pairs whose look-alike is the twin of their point
there, or what became of the rigid maps fitted to them (failed, made elsewhere, skipped
near another hypothesis, ``max_places`` reached).

Only the seeds the place check's constants are chosen on (0-4) should be diagnosed."""

from __future__ import annotations

import argparse
import collections
import logging
from dataclasses import replace

import numpy as np

import cwloc.localizer as localizer_module
from cwloc.localizer import Localizer
from cwloc.model.camera import read_intrinsics_file
from cwloc.params import LocalizeParams
from cwloc.verify import places
from cwloc.verify.guided import log10_binom_sf
from cwloc_scenes.street import street_scene

from .data import SCENES
from .realistic import BENCH_STREET, INDEX_CACHE, _mat, _right

log = logging.getLogger(__name__)


def _observe():
    """Wrap the engine's place check to keep its last verdict and hypotheses (observes only)."""
    seen = {"fitted": {}, "groups": [], "transfers": [], "rival": None}
    original, original_evidence = places.verify_place, places.evidence
    original_groups, original_transfer = places.look_alike_places, places.rigid_transfer
    original_rival, original_hypotheses = places.find_rival, places.hypotheses

    original_pairs = places.look_alike_pairs

    def hypotheses(index, photo_xy, desc, feature, point, best, *args):
        seen["groups"], seen["transfers"], seen["best"] = [], [], best
        seen["index"], seen["pairs"] = index, (np.zeros(0, np.int64),) * 3
        hyps = original_hypotheses(index, photo_xy, desc, feature, point, best, *args)
        seen["source"] = {id(h): _source(h, seen) for h in hyps}  # before any refinement
        return hyps

    def pairs(*args):
        seen["pairs"] = original_pairs(*args)
        return seen["pairs"]

    def groups(*args):
        seen["groups"] = original_groups(*args)
        return seen["groups"]

    def transfer(src, dst, *args):
        fit = original_transfer(src, dst, *args)
        seen["transfers"].append((src, dst, fit))
        return fit

    def rival(*args):
        seen["rival"] = original_rival(*args)
        return seen["rival"]

    def wrapped(*args, **kwargs):
        verdict = original(*args, **kwargs)
        seen["verdict"] = verdict
        return verdict

    def evidence(index, pred, matches, fitted, claimed, cell=0.0):
        ev = original_evidence(index, pred, matches, fitted, claimed, cell)
        keep = ~np.isin(pred.points, fitted)
        found = matches.found[keep] & ~index.point_repeated[pred.points[keep]]
        lost = int((found & np.isin(matches.feature[keep], claimed)).sum())
        seen["fitted"][id(ev)] = (int((~index.point_repeated[fitted]).sum()), lost)
        return ev

    localizer_module.verify_place = wrapped
    places.evidence = evidence
    places.hypotheses, places.look_alike_places = hypotheses, groups
    places.rigid_transfer, places.find_rival = transfer, rival
    places.look_alike_pairs = pairs
    return seen


def _row(h, fitted: dict, truth_places) -> str:
    u, r = h.evidence.unique, h.evidence.repeated
    # unique points among the inliers the evidence left out; found unique points whose
    # feature another place claims (the rest of found - support: amid repeated points)
    c, lost = fitted[id(h.evidence)]
    n = u.predicted
    bound = log10_binom_sf(u.support + c, n + c, u.expected / n if n else 0.0)
    at = [j for j, t in enumerate(truth_places) if _right(h.pose.cam_from_world, t)]
    return (f"    {h.verdict or '-':18s} place {at[0] if at else '?'} inl {h.num_inliers:4d} "
            f"uniq-inl {c:3d} | U {u.support}/{u.found}/{n} claimed {lost} exp {u.expected:.1f} "
            f"log10p {u.log10_p:6.1f} (with inliers {bound:6.1f}) | R {r.found}/{r.predicted} "
            f"log10p {r.log10_p:6.1f} | ruled_out {h.log10_ruled_out:6.1f} "
            f"explains {places.explains_its_unique(h)}")  # fmt: skip


def diagnose(
    seed: int, method: str, kind: str, seen: dict, summary: collections.Counter, verbose: bool
) -> None:
    scene = street_scene(replace(BENCH_STREET, seed=seed), SCENES)
    loc = Localizer.open(scene.root, cache_dir=INDEX_CACHE)
    intr = read_intrinsics_file(scene.intrinsics_file)
    params = LocalizeParams(method=method)
    for p in scene.photos + scene.negatives:
        if p.kind != kind:
            continue
        seen["fitted"].clear()
        seen.pop("verdict", None)
        res = loc.localize(scene.path(p), params, intr[p.name])
        truth = [_mat(t) for t in p.places] or ([_mat(p.pose)] if kind != "negative" else [])
        if res.status == "localized":
            right = kind != "negative" and _right(res.cam_from_world, _mat(p.pose))
            summary[(method, "correct" if right else "WRONG")] += 1
            if verbose and not right:
                v = seen["verdict"]
                print(f"seed {seed} {method} {p.name} ({kind}): WRONG, level {v.level:.1f}")
                for h in v.candidates + v.rejected:
                    print(_row(h, seen["fitted"], truth))
            continue
        v = seen.get("verdict")
        if v is None or res.status == "not_localized":
            summary[(method, "not_localized")] += 1
            continue
        hyps = v.candidates + v.rejected
        level = v.level
        has_true = any(_right(h.pose.cam_from_world, _mat(p.pose)) for h in v.candidates)
        decided = [h for h in hyps if h.evidence.unique.log10_p <= level]
        explains = [h for h in decided if places.explains_its_unique(h)]
        if not decided:
            branch = "a: no unique p beyond level"
        elif not explains:
            branch = "a: explains_its_unique failed"
        else:
            branch = "b: decided, another not ruled out"
        summary[(method, f"ambiguous {'true' if has_true else 'MISSING'} {branch}")] += 1
        if verbose:
            print(f"seed {seed} {method} {p.name} true place {p.true_place}: {res.status}, "
                  f"{branch}, level {level:.1f}")  # fmt: skip
            for h in hyps:
                print(_row(h, seen["fitted"], truth))


def _twin_map(a: np.ndarray, b: np.ndarray):
    """The world map taking what pose ``a`` sees to where pose ``b`` sees it (twin poses)."""
    return lambda x: (x @ a[:, :3].T + a[:, 3] - b[:, 3]) @ b[:, :3]


def _source(h, seen) -> str:
    if h.pose is seen["best"]:
        return "best"
    if seen["rival"] is not None and h.pose is seen["rival"]:
        return "rival"
    for g, (f, _, _) in enumerate(seen["groups"]):
        if h.feature is f:
            return f"look-alikes {g}"
    return "?"


def _why_missing(j: int, truth: list, seen: dict, hyps: list, p) -> str:
    """Why no hypothesis stands within the place radius of place ``j``: the look-alike
    pairs whose look-alike is the twin of their point there (by the truth's twin poses),
    and what became of the places (groups) holding them."""
    index = seen["index"]
    xyz = index.model.xyz
    tol = 2 * places.TRANSFER_TOLERANCE * index.place_radius
    maps = [_twin_map(t, truth[j]) for k, t in enumerate(truth) if k != j]

    def there(a, b):  # pairs (a → b) whose look-alike b is the twin of a at place j
        near = [np.linalg.norm(m(a) - b, axis=1) < tol for m in maps]
        return np.any(near, axis=0) if near else np.zeros(len(a), dtype=bool)

    mf, ms, mp = seen["pairs"]
    total = int(there(xyz[ms], xyz[mp]).sum())
    if total < places.TRANSFER_MIN:
        return (f"too few look-alike pairs there: {total} of {len(mf)} pairs "
                f"({len(np.unique(mf))} features)")  # fmt: skip
    line = []
    for g, grp in enumerate(seen["groups"]):
        n = int(there(xyz[grp[1]], xyz[grp[2]]).sum())
        if n:
            line.append(f"group {g} has {n}/{len(grp[0])}")
    for a, b, fit in seen["transfers"]:
        hit = there(a, b)
        if not hit.any():
            continue
        if fit is None:
            line.append(f"map on {len(a)} pairs ({hit.sum()} there): failed")
        else:
            agree = fit[2]
            where = "made elsewhere" if (hit & agree).sum() * 2 < agree.sum() else "skipped"
            line.append(f"map on {len(a)} pairs ({hit.sum()} there): {agree.sum()} agree, "
                        f"{(hit & agree).sum()} of them there: {where}")  # fmt: skip
    if len(seen["groups"]) >= p.max_places - 1 or len(hyps) >= p.max_places:
        line.append("max_places reached")
    return f"{total} pairs there; " + "; ".join(line)


def diagnose_candidates(seed: int, method: str, seen: dict, summary: collections.Counter,
                        verbose: bool) -> None:  # fmt: skip
    """No-context photos: per place of the design, the hypothesis made within the place
    radius and its verdict, or why none was made."""
    scene = street_scene(replace(BENCH_STREET, seed=seed), SCENES)
    loc = Localizer.open(scene.root, cache_dir=INDEX_CACHE)
    intr = read_intrinsics_file(scene.intrinsics_file)
    params = LocalizeParams(method=method)
    for ph in scene.photos:
        if ph.kind != "no_context":
            continue
        seen.pop("verdict", None)
        seen["best"] = None
        res = loc.localize(scene.path(ph), params, intr[ph.name])
        truth = [_mat(t) for t in ph.places]
        v = seen.get("verdict")
        cands = [c for c in (v.candidates if v else [])]
        ok = res.status == "ambiguous" and any(
            _right(c.pose.cam_from_world, truth[ph.true_place]) for c in cands
        )
        out = [f"seed {seed} {method} {ph.name}: {res.status}, true place {ph.true_place} of "
               f"{len(truth)}: {'a candidate' if ok else 'MISSING'}"]  # fmt: skip
        if seen["best"] is None:
            why = f"no place check ({res.reason})"
            out.append("    " + why)
            summary[(method, f"missing: {why.split('(')[0].strip()}")] += not ok
            if verbose:
                print("\n".join(out))
            continue
        hyps = v.candidates + v.rejected
        index = seen["index"]
        for j, t in enumerate(truth):
            centre = -t[:, :3].T @ t[:, 3]
            near = [h for h in hyps if np.linalg.norm(h.center - centre) <= index.place_radius]
            tag = "TRUE " if j == ph.true_place else "     "
            if near:
                desc = ", ".join(
                    f"{seen['source'][id(h)]} {h.verdict}"
                    f"{'' if _right(h.pose.cam_from_world, t) else ' (pose off)'}"
                    for h in near)  # fmt: skip
                why = "" if ok or j != ph.true_place else next(
                    (f"made, {h.verdict}" for h in near if h.verdict != "candidate"),
                    "made, pose off")  # fmt: skip
            else:
                desc = _why_missing(j, truth, seen, hyps, params)
                why = desc.split(":")[0] if "too few" in desc else desc.split(": ")[-1]
            out.append(f"    {tag}place {j}: {desc}")
            if j == ph.true_place and not ok:
                summary[(method, f"missing: {why}")] += 1
        summary[(method, "true place a candidate")] += ok
        if verbose:
            print("\n".join(out))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--methods", nargs="+", default=["cw", "global"])
    ap.add_argument("--kind", choices=("context", "no_context", "negative"), default="context")
    ap.add_argument("-q", "--quiet", action="store_true", help="the summary only")
    a = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    summary: collections.Counter = collections.Counter()
    seen = _observe()
    for seed in a.seeds:
        for m in a.methods:
            if a.kind == "no_context":
                diagnose_candidates(seed, m, seen, summary, not a.quiet)
            else:
                diagnose(seed, m, a.kind, seen, summary, not a.quiet)
    for k, n in sorted(summary.items()):
        print(f"{k[0]:8s} {k[1]:50s} {n}")


if __name__ == "__main__":
    main()
