"""The typed result of localizing one photo, and its JSON / pose-file forms."""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from cwloc.cache import open_atomic, write_atomic
from cwloc.errors import CwlocError
from cwloc.model.camera import (
    Intrinsics,
    format_pose_line,
    projection_center,
    qvec_to_rotmat,
    rotmat_to_qvec,
)

log = logging.getLogger(__name__)

STREAM_VERSION = 1  # format of the results stream (ResultStream)
STAGES = ("features", "forward", "ratio_test", "back_matching", "ransac", "verification", "total")


@dataclass
class LocalizationResult:
    """``status``: ``localized``; ``ambiguous`` (several places explain the photo and none
    by structure found only there: ``candidates``, best first); each candidate and each
    ``rejected`` place carries its guided-matching support, expected support and p-value
    (``verify/guided.py``), ``margin`` the decision's; ``not_localized`` (with ``reason``);
    ``error`` (bad input, with ``reason``)."""

    photo: str
    status: str
    reason: str = ""
    method: str = "cw"
    cam_from_world: np.ndarray | None = None  # (3, 4) COLMAP world-to-camera
    intrinsics: Intrinsics | None = None  # used (given / EXIF) or estimated in RANSAC
    focal_source: str = ""  # given | exif | estimated
    num_inliers: int = 0
    inlier_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    inlier_point_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint64))
    inlier_xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    mean_reprojection_error: float = float("nan")
    counts: dict[str, int] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    top_clusters: list[tuple[int, float]] = field(default_factory=list)
    top_images: list[tuple[str, float]] = field(default_factory=list)
    params: dict = field(default_factory=dict)
    candidates: list[dict] = field(default_factory=list)  # places not ruled out, best first
    rejected: list[dict] = field(default_factory=list)  # places ruled out, with their evidence
    margin: float = 0.0  # log10(threshold / p-value) of the place decision (> 0: passed)
    image_size: int = 0  # long side (px) of the SIFT pass the result comes from
    passes: list[dict] = field(default_factory=list)  # each SIFT pass: size, time, features
    refinement: dict = field(default_factory=dict)  # the full-resolution refinement, if run

    @property
    def name(self) -> str:
        return Path(self.photo).name

    @property
    def localized(self) -> bool:
        return self.status == "localized"

    @property
    def center(self) -> np.ndarray | None:
        return None if self.cam_from_world is None else projection_center(self.cam_from_world)

    def pose_line(self) -> str:
        return format_pose_line(self.name, self.cam_from_world)

    def to_json(self) -> dict:
        out = {
            "photo": self.photo,
            "name": self.name,
            "status": self.status,
            "reason": self.reason,
            "method": self.method,
            "focal_source": self.focal_source,
            "num_inliers": self.num_inliers,
            "mean_reprojection_error": _num(self.mean_reprojection_error),
            "counts": self.counts,
            "timings": {k: round(v, 6) for k, v in self.timings.items()},
            "top_clusters": [[int(c), float(v)] for c, v in self.top_clusters],
            "top_images": [[n, float(v)] for n, v in self.top_images],
            "params": self.params,
            "intrinsics": self.intrinsics.to_dict() if self.intrinsics else None,
            "candidates": self.candidates,
            "rejected": self.rejected,
            "margin": self.margin,
            "image_size": self.image_size,
            "passes": self.passes,
            "refinement": self.refinement,
        }
        if self.cam_from_world is not None:
            out["qvec"] = rotmat_to_qvec(self.cam_from_world[:, :3]).tolist()
            out["tvec"] = self.cam_from_world[:, 3].tolist()
            out["center"] = self.center.tolist()
            out["inliers"] = {
                "point3D_ids": [int(p) for p in self.inlier_point_ids],
                "xy": np.round(self.inlier_xy, 3).tolist(),
            }
        return out

    @classmethod
    def from_json(cls, doc: dict) -> LocalizationResult:
        """The result of :meth:`to_json` (the inliers' 3D points are not in it: empty)."""
        inliers = doc.get("inliers", {})
        error = doc.get("mean_reprojection_error")
        return cls(
            doc["photo"], doc["status"], doc.get("reason", ""), doc.get("method", "cw"),
            cam_from_world=pose_from_json(doc) if "qvec" in doc else None,
            intrinsics=Intrinsics.from_dict(doc["intrinsics"]) if doc.get("intrinsics") else None,
            focal_source=doc.get("focal_source", ""), num_inliers=doc.get("num_inliers", 0),
            inlier_xy=np.asarray(inliers.get("xy", np.zeros((0, 2))), float).reshape(-1, 2),
            inlier_point_ids=np.asarray(inliers.get("point3D_ids", []), np.uint64),
            mean_reprojection_error=float("nan") if error is None else float(error),
            counts=doc.get("counts", {}), timings=doc.get("timings", {}),
            top_clusters=[(int(c), float(v)) for c, v in doc.get("top_clusters", [])],
            top_images=[(n, float(v)) for n, v in doc.get("top_images", [])],
            params=doc.get("params", {}), candidates=doc.get("candidates", []),
            margin=doc.get("margin", 0.0),
        )  # fmt: skip

    def posed_candidates(self) -> list[LocalizationResult]:
        """An ambiguous result posed at each of its candidate places, best first (the best
        pose alone when the engine found no rival). A rival has no inliers or error of its
        own here."""
        rivals = [
            replace(
                self,
                cam_from_world=pose_from_json(c),
                intrinsics=Intrinsics.from_dict(c["intrinsics"]),
                num_inliers=int(c["num_inliers"]),
                inlier_xy=np.zeros((0, 2)),
                inlier_point_ids=np.zeros(0, np.uint64),
                inlier_xyz=np.zeros((0, 3)),
                mean_reprojection_error=float("nan"),
            )  # fmt: skip
            for c in self.candidates[1:]
        ]
        return [self, *rivals]


def pose_from_json(doc: dict) -> np.ndarray:
    """(3, 4) cam_from_world of a JSON pose (``qvec``, ``tvec``)."""
    return np.hstack([qvec_to_rotmat(np.array(doc["qvec"])), np.c_[doc["tvec"]]])


def evidence_summary(candidate: dict) -> str:
    """One line of a candidate place's guided-matching evidence: support / predicted points,
    the support chance would give and the p-value, on unique and on repeated structure."""
    parts = []
    for kind in ("unique", "repeated"):
        e = candidate.get(kind)
        if e:
            parts.append(f"{kind} {e['support']}/{e['predicted']} (chance {e['expected']:.1f}, "
                         f"p 1e{e['log10_p']:.0f})")  # fmt: skip
    return ", ".join(parts) or "no evidence"


def _num(value: float) -> float | None:
    return None if not np.isfinite(value) else float(value)


def stream_path(out: Path) -> Path:
    """The JSON-lines file beside ``out`` that results stream to (``r.json`` → ``r.jsonl``)."""
    out = Path(out)
    return (
        out.with_suffix(".jsonl") if out.suffix == ".json" else out.with_name(out.name + ".jsonl")
    )


class ResultStream:
    """Results on disk as photos finish: a header line ``{"cwloc_results": 1, "run": …,
    "photos": N}``, then one line ``{"result": …, "pose_line": …}`` per photo, each appended
    with one ``write``. A run killed mid-write leaves at most a torn last line: reopening
    drops it. ``resume`` keeps the photos already there (the same run only)."""

    def __init__(self, path: Path, run: dict, photos: int, resume: bool) -> None:
        self.path = Path(path)
        self.offsets: dict[str, int] = {}  # photo → byte offset of its line
        end = self._read(run, resume) if self.path.exists() else None
        if end is None:
            self.offsets.clear()
            header = {"cwloc_results": STREAM_VERSION, "run": run, "photos": photos}
            write_atomic(self.path, (json.dumps(header) + "\n").encode())
        else:
            os.truncate(self.path, end)  # a torn last line
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)

    def _read(self, run: dict, resume: bool) -> int | None:
        """Index the lines of an existing stream; the end of its last whole line, or None
        when it is to be replaced."""
        with open(self.path, "rb") as f:
            header = _parse_line(f.readline())
            if not isinstance(header, dict) or header.get("cwloc_results") != STREAM_VERSION:
                raise CwlocError(f"{self.path}: not a cwloc results file; move it or choose "
                                 "another --out")  # fmt: skip
            end, torn = f.tell(), None
            for number, line in enumerate(f, 2):
                record = _parse_line(line)
                if record is None:
                    torn = torn or number
                    continue
                if torn:
                    raise CwlocError(f"{self.path}: line {torn} is damaged")
                self.offsets[record["result"]["photo"]] = end
                end += len(line)
        if torn:
            log.warning("%s: dropping the torn last line (a run killed mid-write)", self.path)
        if resume:
            if header["run"] != run:
                raise CwlocError(f"{self.path}: results of another model, index or parameters; "
                                 "--resume continues only the same batch")  # fmt: skip
            return end
        if len(self.offsets) < header.get("photos", 0):
            raise CwlocError(
                f"{self.path}: an unfinished batch ({len(self.offsets)} of {header['photos']} "
                "photos done): add --resume to finish it, or remove the file to start over"
            )
        return None

    def __contains__(self, photo: str) -> bool:
        return photo in self.offsets

    def append(self, result: LocalizationResult) -> None:
        pose = result.pose_line() if result.cam_from_world is not None else None
        data = (json.dumps({"result": result.to_json(), "pose_line": pose}) + "\n").encode()
        offset = os.lseek(self._fd, 0, os.SEEK_END)
        while data:
            data = data[os.write(self._fd, data) :]
        self.offsets[result.photo] = offset

    def close(self) -> None:
        os.close(self._fd)

    def records(self, photos: list[str]) -> Iterator[dict]:
        """The lines of the given photos that are done, in the given order."""
        with open(self.path, "rb") as f:
            for photo in photos:
                if photo in self.offsets:
                    f.seek(self.offsets[photo])
                    yield json.loads(f.readline())

    def write_outputs(
        self,
        photos: list[str],
        out: Path | None,
        poses: Path | None,
        include_ambiguous: bool = False,
        extra: dict | None = None,
    ) -> None:
        """``--out`` and ``--poses`` from the stream, in the order of ``photos``."""
        if out:
            write_results(out, (r["result"] for r in self.records(photos)), extra)
        if poses:
            wanted = ("localized", "ambiguous") if include_ambiguous else ("localized",)
            lines = (r["pose_line"] for r in self.records(photos)
                     if r["result"]["status"] in wanted)  # fmt: skip
            write_poses(poses, lines)


def _parse_line(line: bytes) -> dict | None:
    if not line.endswith(b"\n"):
        return None
    try:
        return json.loads(line)
    except ValueError:
        return None


def write_results(path: Path, results: Iterable[dict], extra: dict | None = None) -> None:
    """All results (their ``to_json()``) as one JSON document, ``json.dumps(doc, indent=1)``
    written piece by piece to a temporary file that then replaces ``path``."""
    head = json.dumps(extra, indent=1)[:-2] + "," if extra else "{"
    with open_atomic(Path(path)) as f:
        f.write((head + '\n "results": [').encode())
        sep = "\n"
        for r in results:
            item = "\n".join("  " + line for line in json.dumps(r, indent=1).splitlines())
            f.write((sep + item).encode())
            sep = ",\n"
        f.write(("\n ]\n}" if sep != "\n" else "]\n}").encode())


def write_poses(path: Path, lines: Iterable[str]) -> None:
    """hloc's pose file: one ``name qw qx qy qz tx ty tz`` line per pose."""
    with open_atomic(Path(path)) as f:
        for line in lines:
            f.write((line + "\n").encode())
