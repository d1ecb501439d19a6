"""Markdown forms of the benchmark rows."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from .eval import RECALL_THRESHOLDS, TOP_K, MethodRow, RecognitionRow, recall_key


def fmt(v, digits: int = 3) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "**no**"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return "—"
        if v != 0 and (abs(v) >= 1e5 or abs(v) < 10 ** -(digits + 1)):
            return f"{v:.2e}"
        return f"{v:.{digits}g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def ms(seconds: float) -> str:
    return fmt(seconds * 1000, 3) if math.isfinite(seconds) else "—"


def table(headers: Sequence[str], rows: Sequence[Sequence]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += [
        "| " + " | ".join(c if isinstance(c, str) else fmt(c) for c in r) + " |" for r in rows
    ]
    return "\n".join(lines)


PAPER_STAGES = ("forward", "ratio_test", "back_matching", "ransac")


def _stages(rows: Sequence[MethodRow]) -> list[str]:
    seen: list[str] = []
    for r in rows:
        seen += [k for k in r.stage_median if k not in seen]
    return seen


def _other(row: MethodRow) -> float:
    """Median time of the stages outside the paper's four (e.g. a filter of another method),
    summed; nan when the method has none. A stage's CPU time (``verification_cpu``) is the
    same work as its wall time and is not added to it."""
    vals = [v for k, v in row.stage_median.items()
            if k not in PAPER_STAGES and not k.endswith("_cpu") and math.isfinite(v)]  # fmt: skip
    return float(sum(vals)) if vals else float("nan")


def method_table(rows: Sequence[MethodRow], unit: str = "m", recall: bool = True) -> str:
    """The Table-4 layout (times are medians per photo, in ms; SIFT apart)."""
    stages = [s for s in PAPER_STAGES if s in _stages(rows)]
    rec_heads = [f"recall {m:g} m, {d:g}°" for m, d in RECALL_THRESHOLDS] if recall else []
    headers = [
        "method",
        "localized",
        "mean inliers",
        "inlier ratio",
        f"error q1 / median / q3 ({unit})",
        "rot. median (°)",
        f"< {_low(unit)}",
        f"> {_high(unit)}",
        *rec_heads,
        "negatives falsely localized",
        "SIFT ms",
        *[f"{s} ms" for s in stages],
        "other stages ms",
        "match+RANSAC ms",
        "match+RANSAC CPU ms",
    ]
    body = []
    for r in rows:
        quart = " / ".join(fmt(v) for v in (r.error_q1, r.error_median, r.error_q3))
        recs = [fmt(r.recall[recall_key(m, d)]) for m, d in RECALL_THRESHOLDS] if recall else []
        body.append(
            [
                r.label,
                f"{r.localized}/{r.queries}",
                fmt(r.mean_inliers, 4),
                fmt(r.inlier_ratio),
                quart,
                fmt(r.rotation_median),
                str(r.under_low),
                str(r.over_high),
                *recs,
                f"{r.false_positives}/{r.negatives}",
                ms(r.sift_median),
                *[ms(r.stage_median.get(s, float("nan"))) for s in stages],
                ms(_other(r)),
                ms(r.match_ransac_median),
                ms(r.cpu_median),
            ]
        )
    return table(headers, body)


def _low(unit: str) -> str:
    return "0.25 m" if unit == "m" else "0.25 %"


def _high(unit: str) -> str:
    return "5 m" if unit == "m" else "5 %"


def clusters_tables(rows: Sequence[tuple[str, str, MethodRow]]) -> tuple[str, str]:
    """Tables 1 (accuracy) and 2 (time per stage) of the seed: (clusters, method) rows."""
    acc = [
        [
            c,
            m,
            f"{r.localized}/{r.queries}",
            fmt(r.mean_inliers, 4),
            fmt(r.inlier_ratio),
            fmt(r.error_median),
        ]
        for c, m, r in rows
    ]
    t1 = table(
        ["clusters", "matching", "localized", "mean inliers", "inlier ratio", "median error (m)"],
        acc,
    )
    seen = _stages([r for _, _, r in rows])
    stages = [s for s in PAPER_STAGES if s in seen] + [s for s in seen if s not in PAPER_STAGES]
    times = [
        [
            c,
            m,
            *[ms(r.stage_median.get(s, float("nan"))) for s in stages],
            ms(r.match_ransac_median),
            ms(r.cpu_median),
        ]
        for c, m, r in rows
    ]
    heads = ["clusters", "matching", *[f"{s} ms" for s in stages], "total ms (no SIFT)", "CPU ms"]
    t2 = table(heads, times)
    return t1, t2


def recognition_table(rows: Sequence[RecognitionRow]) -> str:
    body = [
        [
            r.n_f,
            str(r.queries),
            *[fmt(r.top[k]) for k in TOP_K],
            str(r.localized),
            ms(r.match_ransac_median),
        ]
        for r in rows
    ]
    return table(
        ["N_F", "queries", *[f"top-{k}" for k in TOP_K], "localized", "match+RANSAC ms"], body
    )


@dataclass
class TargetRow:
    target: str
    source: str  # issue number
    measured: str
    met: bool | None  # None: not measured in this run


def targets_table(rows: Sequence[TargetRow]) -> str:
    body = [
        [
            t.target,
            t.source,
            t.measured,
            "not measured" if t.met is None else ("yes" if t.met else "**NO**"),
        ]
        for t in rows
    ]
    return table(["target", "issue", "measured", "met?"], body)
