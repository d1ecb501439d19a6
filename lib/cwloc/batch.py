"""A batch of photos split across worker processes (``cwloc localize --jobs N``).

Each worker (started with 'spawn': no state shared with the parent) opens the localizer once,
from the cache the parent filled, and localizes the photos it is given; results come back in
input order. A worker that dies (a crash in native code on some photo) costs only that photo:
the pool is restarted, the photo that was running is retried alone and, if it kills its
worker again, reported as an error.

Results come back as files: ProcessPoolExecutor's parent keeps its result pipe's write end
open, so a worker killed while sending a result larger than one atomic pipe write (PIPE_BUF,
4 KiB on Linux) leaves the parent waiting forever for the rest of that message (reproduced on
CPython 3.11.7 with a worker SIGKILLed mid-send). Only a file's name crosses the pipe, in one
atomic write; a worker killed before sending it has its photo retried like any other.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import pickle
import signal
import tempfile
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

from cwloc.model.camera import Intrinsics
from cwloc.params import IndexParams, LocalizeParams
from cwloc.results import LocalizationResult

log = logging.getLogger(__name__)

_localizer = None  # the worker process's Localizer
_outbox: Path | None = None  # the folder the worker writes its results into


@dataclass(frozen=True)
class Task:
    photo: Path
    params: LocalizeParams
    intrinsics: Intrinsics | None


@dataclass(frozen=True)
class Source:
    """Where the workers find the model and its cached index."""

    model: Path
    database: Path | None
    index_params: IndexParams
    cache_dir: Path | None


def localize_in_processes(source: Source, tasks: list[Task], jobs: int) -> Iterator:
    """LocalizationResult of each task, in order, computed by ``jobs`` worker processes."""
    with tempfile.TemporaryDirectory(prefix="cwloc-batch-") as outbox:
        start = 0
        while start < len(tasks):
            done = yield from _run_pool(_pool(source, min(jobs, len(tasks) - start), outbox),
                                        tasks[start:], jobs)  # fmt: skip
            start += done
            if start < len(tasks):  # the pool broke at tasks[start]: run that one alone
                yield from _isolate(_pool(source, 1, outbox), tasks[start])
                start += 1


def _run_pool(pool: ProcessPoolExecutor, tasks: list[Task], jobs: int):
    """Yield results in order until the pool breaks; return how many tasks were yielded.

    At most ``jobs`` photos are handed to the pool at a time: the pool would move more into
    its call queue, out of ``cancel_futures``' reach, and Ctrl-C would then wait for them."""
    futures: dict[int, Future] = {}
    submitted = 0
    try:
        for i in range(len(tasks)):
            try:
                while not (i in futures and futures[i].done()):
                    running = [f for f in futures.values() if not f.done()]
                    while submitted < len(tasks) and len(running) < jobs:
                        futures[submitted] = pool.submit(_localize, tasks[submitted])
                        running.append(futures[submitted])
                        submitted += 1
                    wait(running, return_when=FIRST_COMPLETED)
                result = _collect(futures.pop(i).result())
            except BrokenProcessPool:  # from result(), or from submit() once a worker died
                log.warning("a worker process died; restarting the pool")
                return i
            yield result
        return len(tasks)
    finally:  # also on Ctrl-C in the parent: drop the queued photos
        pool.shutdown(wait=False, cancel_futures=True)


def _isolate(pool: ProcessPoolExecutor, task: Task):
    try:
        result = _collect(pool.submit(_localize, task).result())
    except BrokenProcessPool:
        result = crashed(task, "the worker process crashed on this photo")
    finally:
        pool.shutdown(wait=False, cancel_futures=True)
    yield result


def _collect(name: str) -> LocalizationResult:
    """The result a worker wrote to ``name`` (then removed)."""
    path = Path(name)
    with path.open("rb") as f:
        result = pickle.load(f)
    path.unlink()
    return result


def crashed(task: Task, reason: str) -> LocalizationResult:
    """The error result of a photo whose worker died."""
    result = LocalizationResult(str(task.photo), "error", method=task.params.method,
                                params=task.params.to_dict())  # fmt: skip
    result.reason = f"{task.photo}: {reason}"
    return result


def _pool(source: Source, jobs: int, outbox: str) -> ProcessPoolExecutor:
    return ProcessPoolExecutor(
        jobs,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init_worker,
        initargs=(source, logging.getLogger("cwloc").getEffectiveLevel(), outbox),
    )


def _init_worker(source: Source, level: int, outbox: str) -> None:
    import pycolmap

    from cwloc.localizer import Localizer

    global _localizer, _outbox
    _outbox = Path(outbox)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    pycolmap.logging.minloglevel = 2
    _localizer = Localizer.open(source.model, source.database, source.index_params,
                                source.cache_dir)  # fmt: skip


def _localize(task: Task) -> str:
    """Localize ``task`` into a file of the outbox; its name is what crosses the pipe."""
    result = _localizer.localize(task.photo, task.params, task.intrinsics)
    fd, name = tempfile.mkstemp(suffix=".pickle", dir=_outbox)
    with os.fdopen(fd, "wb") as f:
        pickle.dump(result, f, protocol=pickle.HIGHEST_PROTOCOL)
    return name
