"""``cwloc`` command line: build (or check) the cached index of a COLMAP model, and localize
photos against it."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from cwloc import __version__
from cwloc.argparams import (
    add_all_params,
    add_io_options,
    add_params,
    build_params,
    params_from_args,
)
from cwloc.batch import Source, Task, localize_in_processes
from cwloc.cache import cache_root, write_atomic
from cwloc.clip.read import Frame, open_clip
from cwloc.clip.run import localize_clip
from cwloc.cluster import localize_on_dask
from cwloc.errors import CwlocError
from cwloc.localizer import Localizer
from cwloc.model.camera import Intrinsics, read_intrinsics_file
from cwloc.model.reader import resolve_paths
from cwloc.params import ClipParams, IndexParams
from cwloc.results import LocalizationResult, ResultStream, stream_path, write_poses

log = logging.getLogger("cwloc")
PROGRESS_EVERY = 10.0  # seconds between progress lines when stderr is not a terminal


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args, rest = parser.parse_known_args(argv)
    if rest:  # argparse ends PHOTO... (nargs="*") at the first option: photos after options
        if getattr(args, "func", None) is not _cmd_localize or any(a.startswith("-") for a in rest):
            parser.error(f"unrecognized arguments: {' '.join(rest)}")
        args.photos += [Path(a) for a in rest]
    logging.basicConfig(
        level=logging.DEBUG
        if args.verbose
        else logging.INFO
        if not args.quiet
        else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    _quiet_pycolmap()
    try:
        return args.func(args)
    except CwlocError as err:
        print(f"cwloc: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cwloc: interrupted", file=sys.stderr)
        return 130
    except OSError as err:  # writing an output (or reading an input) failed
        print(f"cwloc: error: {err.filename or ''}: {err.strerror or err}", file=sys.stderr)
        return 2
    except Exception as err:  # a bug: one line, the traceback with -v
        log.debug("internal error", exc_info=True)
        print(f"cwloc: error: internal error ({type(err).__name__}: {err}); rerun with -v "
              "for details", file=sys.stderr)  # fmt: skip
        return 2


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cwloc", description=__doc__)
    parser.add_argument("--version", action="version", version=f"cwloc {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true")
    parser.add_argument("-q", "--quiet", action="store_true")
    sub = parser.add_subparsers(required=True, metavar="COMMAND")

    index = sub.add_parser("index", help="build (or check) the cached index of a model")
    _model_arg(index)
    add_io_options(index, outputs=False)
    add_params(index, IndexParams)
    index.set_defaults(func=_cmd_index)

    loc = sub.add_parser("localize", help="localize photos against a model")
    _model_arg(loc)
    loc.add_argument("photos", nargs="*", type=Path, metavar="PHOTO")
    loc.add_argument("--photo-list", type=Path, metavar="FILE",
                     help="also the photos listed in FILE, one path a line")  # fmt: skip
    add_io_options(loc)
    loc.add_argument("--jobs", type=int, default=1, metavar="N",
                     help="localize in N processes (each holds the index in memory)")  # fmt: skip
    loc.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="localize on a Dask cluster: tcp://HOST:PORT, or local:N for N local "
        "worker processes (needs cwloc[cluster]; --cache-dir on shared storage)",
    )
    loc.add_argument(
        "--resume",
        action="store_true",
        help="skip the photos already in the results stream beside --out/--poses",
    )
    add_all_params(loc)
    loc.set_defaults(func=_cmd_localize)

    clip = sub.add_parser("clip", help="localize every frame of a clip into one camera path")
    _model_arg(clip)
    clip.add_argument(
        "clip", type=Path, metavar="CLIP",
        help="a movie file, a folder of frames or a pattern like frame_%%04d.png",
    )  # fmt: skip
    add_io_options(clip, ambiguous=False)
    clip.add_argument(
        "--resume", action="store_true",
        help="reuse the frames already in the results stream beside --out/--poses",
    )  # fmt: skip
    add_all_params(clip)
    add_params(clip, ClipParams)
    clip.set_defaults(func=_cmd_clip)
    return parser


def _model_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", type=Path, help="COLMAP sparse folder or workspace folder")


def _progress_printer(label: str):
    last = [0.0]

    def progress(stage: str, fraction: float) -> None:
        now = time.monotonic()
        if sys.stderr.isatty() and (now - last[0] > 0.2 or fraction >= 1):
            last[0] = now
            print(f"\r{label}: {stage} {100 * fraction:3.0f}%\033[K", end="", file=sys.stderr)

    return progress


def _open(args: argparse.Namespace, index_params: IndexParams) -> Localizer:
    t = time.perf_counter()
    loc = Localizer.open(args.model, args.database, index_params, args.cache_dir,
                         progress=_progress_printer("index"))  # fmt: skip
    if sys.stderr.isatty():
        print(file=sys.stderr)
    m = loc.model
    log.info("model ready in %.2f s: %d images, %d points, %d views, %d clusters",
             time.perf_counter() - t, m.num_images, m.num_points, m.num_views,
             loc.index.num_clusters)  # fmt: skip
    return loc


def _cmd_index(args: argparse.Namespace) -> int:
    _open(args, build_params(IndexParams, args))
    return 0


def _cmd_localize(args: argparse.Namespace) -> int:
    index_params, params = params_from_args(args)
    photos = _photo_list(args)
    intrinsics = read_intrinsics_file(args.intrinsics) if args.intrinsics else {}
    if args.jobs < 1:
        raise CwlocError("--jobs must be ≥ 1")
    if args.resume and not (args.out or args.poses):
        raise CwlocError("--resume needs --out or --poses (their results file is resumed)")
    tasks = [Task(p, params, _intrinsics_for(p, intrinsics)) for p in photos]
    if args.scheduler:  # the workers open (or build) the index: only its key is needed here
        paths = resolve_paths(args.model, args.database)
        cache_dir = cache_root(args.cache_dir).resolve()  # shared by the workers
        key, loc = paths.content_key(cache_dir, index_params.key()), None
    else:
        loc = _open(args, index_params)
        paths, cache_dir, key = loc.model.paths, args.cache_dir, loc.key
    meta = {"model": str(paths.sparse), "database": str(paths.database), "index_key": key,
            "index_params": index_params.key()}  # fmt: skip
    stream = None
    if args.out or args.poses:
        run = {**meta, "params": params.to_dict()}
        stream = ResultStream(stream_path(args.out or args.poses), run, len(tasks), args.resume)
    todo = [i for i, t in enumerate(tasks) if stream is None or str(t.photo) not in stream]
    if len(todo) < len(tasks):
        log.info("resuming: %d of %d photos already done", len(tasks) - len(todo), len(tasks))
    source = Source(paths.sparse, paths.database, index_params, cache_dir)
    pending = [tasks[i] for i in todo]
    if args.scheduler:
        results = localize_on_dask(source, pending, args.scheduler)
    elif args.jobs > 1 and len(pending) > 1:  # the workers load the index just cached: free ours
        del loc
        results = enumerate(localize_in_processes(source, pending, args.jobs))
    else:
        results = enumerate(_localize_here(loc, pending, todo, len(tasks)))
    counter = _Counter(len(pending))
    try:
        for k, result in results:
            if stream is not None:
                stream.append(result)
            counter.add(result)
            if sys.stderr.isatty():
                print("\r\033[K", end="", file=sys.stderr)
            print(_summary_line(_label(todo[k], tasks), result), flush=True)
            counter.show()
    finally:  # an interrupted batch still writes what it has done
        if stream is not None:
            stream.close()
            stream.write_outputs([str(t.photo) for t in tasks], args.out, args.poses,
                                 args.write_ambiguous, meta)  # fmt: skip
    if stream is not None:  # the whole batch, resumed photos included
        statuses = [r["result"]["status"] for r in stream.records([str(t.photo) for t in tasks])]
    else:
        statuses = counter.statuses
    failed = statuses.count("error")
    log.info("%d of %d photos localized, %d ambiguous, %d unusable",
             statuses.count("localized"), len(statuses), statuses.count("ambiguous"),
             failed)  # fmt: skip
    return 1 if failed else 0


def _cmd_clip(args: argparse.Namespace) -> int:
    index_params, params = params_from_args(args)
    clip = open_clip(args.clip, build_params(ClipParams, args))
    table = read_intrinsics_file(args.intrinsics) if args.intrinsics else {}
    if len(table) > 1:
        raise CwlocError(f"{args.intrinsics}: one camera for the clip, not {len(table)}")
    intrinsics = next(iter(table.values()), None)
    if intrinsics is not None and (intrinsics.width, intrinsics.height) != (
        clip.width,
        clip.height,
    ):
        raise CwlocError(f"{args.intrinsics}: a {intrinsics.width}x{intrinsics.height} camera for "
                         f"a {clip.width}x{clip.height} clip")  # fmt: skip
    if args.resume and not (args.out or args.poses):
        raise CwlocError("--resume needs --out or --poses (their results file is resumed)")
    loc = _open(args, index_params)
    stream = None
    if args.out or args.poses:
        run = {"model": str(loc.model.paths.sparse), "index_key": loc.key, "clip": str(clip.path),
               "params": params.to_dict(), "clip_params": clip.params.to_dict(),
               "intrinsics": intrinsics.to_dict() if intrinsics else None}  # fmt: skip
        stream = ResultStream(stream_path(args.out or args.poses), run, len(clip.indices),
                              args.resume)  # fmt: skip
        if stream.offsets:
            log.info("resuming: %d of %d frames already done", len(stream.offsets),
                     len(clip.indices))  # fmt: skip

    def on_frame(i: int, n: int, frame: Frame, raw: LocalizationResult) -> None:
        if sys.stderr.isatty():
            print("\r\033[K", end="", file=sys.stderr)
        how = "tracked" if raw.method == "track" else "cold"
        seconds = raw.timings.get("total", 0.0)
        line = _summary_line(f"[{i + 1}/{n}] {frame.name} ({how})", raw)
        print(line if raw.method != "track" else f"{line.split(', centre')[0]}, {seconds:.2f} s",
              flush=True)  # fmt: skip

    try:
        progress = _progress_printer(f"clip {clip.path.name}")
        result = localize_clip(loc, clip, params, intrinsics, stream, progress, on_frame=on_frame)
    finally:
        if stream is not None:
            stream.close()
    if args.poses:
        write_poses(args.poses, result.pose_lines())
    if args.out:
        write_atomic(args.out, (json.dumps(result.to_json(), indent=1) + "\n").encode())
    c = result.counts()
    log.info("%d frames: %d localized (%d tracked), %d interpolated, %d lost; focal %s (%s)",
             len(result.frames), c["localized"], c["tracked"], c["interpolated"], c["lost"],
             f"{result.intrinsics.fx:.1f} px" if result.intrinsics
             else "per frame" if result.focal_source else "-",
             result.focal_source or "-")  # fmt: skip
    return 0 if c["localized"] else 1


class _Counter:
    """Photos done, failed, rate and ETA of this run, on the console."""

    def __init__(self, total: int) -> None:
        self.total, self.statuses, self.start = total, [], time.monotonic()
        self._shown = self.start

    def add(self, result: LocalizationResult) -> None:
        self.statuses.append(result.status)

    def show(self) -> None:
        now, done = time.monotonic(), len(self.statuses)
        tty = sys.stderr.isatty()
        quiet = not log.isEnabledFor(logging.INFO)
        if quiet or done == self.total or now - self._shown < (0.2 if tty else PROGRESS_EVERY):
            return
        self._shown = now
        rate = done / max(now - self.start, 1e-9)
        eta = (self.total - done) / rate
        line = (f"{done}/{self.total} done, {self.statuses.count('error')} failed, "
                f"{60 * rate:.1f} photos/min, ETA {_duration(eta)}")  # fmt: skip
        if tty:
            print(f"\r{line}\033[K", end="", file=sys.stderr, flush=True)
        else:
            print(line, file=sys.stderr, flush=True)


def _duration(seconds: float) -> str:
    minutes, seconds = divmod(round(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{seconds:02d}" if hours else f"{minutes}:{seconds:02d}"


def _photo_list(args: argparse.Namespace) -> list[Path]:
    photos = list(args.photos)
    if args.photo_list:
        try:
            lines = args.photo_list.read_text().splitlines()
        except OSError as err:
            raise CwlocError(
                f"{args.photo_list}: cannot read the photo list ({err.strerror})"
            ) from None
        photos += [Path(line.strip()) for line in lines if line.strip()]
    if not photos:
        raise CwlocError("no photos: give PHOTO arguments or --photo-list")
    return photos


def _label(i: int, tasks: list[Task]) -> str:
    return f"[{i + 1}/{len(tasks)}] {tasks[i].photo.name}"


def _localize_here(loc: Localizer, pending: list[Task], todo: list[int], total: int):
    for t, i in zip(pending, todo, strict=True):
        progress = _progress_printer(f"[{i + 1}/{total}] {t.photo.name}")
        yield loc.localize(t.photo, t.params, t.intrinsics, progress=progress)


def _intrinsics_for(photo: Path, table: dict[str, Intrinsics]) -> Intrinsics | None:
    return table.get(photo.name) or table.get(str(photo))


def _summary_line(label: str, r: LocalizationResult) -> str:
    if r.localized:
        c = r.center
        return (
            f"{label}: localized, {r.num_inliers} inliers, {r.mean_reprojection_error:.2f} px, "
            f"f={r.intrinsics.fx:.1f} ({r.focal_source}), "
            f"centre ({c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}), {r.timings['total']:.2f} s"
        )
    if r.status == "ambiguous":
        places = ", ".join(
            f"({c['center'][0]:.2f}, {c['center'][1]:.2f}, {c['center'][2]:.2f}) "
            f"{c['num_inliers']} inliers"
            for c in r.candidates
        )
        return f"{label}: ambiguous between {len(r.candidates)} places: {places}"
    return f"{label}: {r.status.replace('_', ' ')}: {r.reason}"


def _quiet_pycolmap() -> None:
    import pycolmap

    pycolmap.logging.minloglevel = 2


if __name__ == "__main__":
    sys.exit(main())
