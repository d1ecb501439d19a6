"""Content-keyed on-disk cache: atomic folder writes, no pickle, stale entries rebuilt.

Entries live in the folder the user chose (``--cache-dir``, the panel's Index cache), else
``$CWLOC_CACHE``, else ``~/.cache/cwloc``; never beside the user's data. An index carries its
cache root (``LocIndex.cache_root``) so the entries derived from it go to the same folder.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tempfile
import time
import zlib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

from cwloc.errors import CwlocError

log = logging.getLogger(__name__)

FORMAT_VERSION = 6
_DIGEST_MEMO = "digests.json"
_RACY_NS = 2_000_000_000  # 2 s: coarser than any file system's timestamp tick


def cache_root(override: Path | None = None) -> Path:
    root = Path(override or os.environ.get("CWLOC_CACHE") or Path.home() / ".cache" / "cwloc")
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise CwlocError(
            f"{root}: cannot create the cache folder ({err.strerror or err}); "
            "choose another with --cache-dir or $CWLOC_CACHE"
        ) from None
    return root


def file_digest(path: Path, root: Path) -> str:
    """SHA-256 of a file's content, memoized so reloads skip rehashing. The memo is keyed by
    (path, size, mtime, ctime, inode): an edit that keeps the size and puts the old mtime
    back (``cp -p``, ``rsync -a``, ``touch -r``) still changes the ctime, which no one can
    set. A file changed less than ``_RACY_NS`` before it was hashed is not memoized (a
    second edit within the same timestamp tick would otherwise go unseen)."""
    path = Path(path).resolve()
    st = path.stat()
    stamp = [st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino]
    memo_path = root / _DIGEST_MEMO
    memo = _read_json(memo_path) or {}
    entry = memo.get(str(path))
    if entry and entry[:-1] == stamp:
        return entry[-1]
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    if time.time_ns() - max(st.st_mtime_ns, st.st_ctime_ns) < _RACY_NS:
        return h.hexdigest()
    memo[str(path)] = [*stamp, h.hexdigest()]
    try:
        write_atomic(memo_path, json.dumps(memo).encode())
    except OSError as err:  # a read-only cache only costs rehashing next time
        log.warning("cannot update %s (%s)", memo_path, err)
    return h.hexdigest()


def content_key(files: list[Path], params: dict, root: Path | None = None) -> str:
    """Key of everything an entry depends on: the files' content (digests memoized in the
    cache ``root``, needed with files) and the parameters."""
    h = hashlib.sha256(f"cwloc-cache-v{FORMAT_VERSION}".encode())
    for path in files:
        h.update(Path(path).name.encode())
        h.update(file_digest(path, root).encode())
    h.update(json.dumps(params, sort_keys=True).encode())
    return h.hexdigest()[:32]


def write_atomic(path: Path, data: bytes) -> None:
    """Write a file through a temporary sibling and ``os.replace``."""
    with open_atomic(path) as f:
        f.write(data)


@contextmanager
def open_atomic(path: Path) -> Iterator[BinaryIO]:
    """A file to write in pieces; it replaces ``path`` only when the block ends normally."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def entry_dir(root: Path, kind: str, key: str) -> Path:
    return root / kind / key


def load_entry(folder: Path, loader: Callable[[Path], object]) -> object | None:
    """Load a complete entry, or None when it is absent or corrupt (then it is removed)."""
    meta = _read_json(folder / "meta.json")
    if meta is None or meta.get("format") != FORMAT_VERSION:
        if folder.exists():
            log.warning("cache entry %s is incomplete or stale: rebuilding", folder)
            shutil.rmtree(folder, ignore_errors=True)
        return None
    damaged = _damaged_file(folder, meta.get("files", {}))
    if damaged:
        log.warning("cache entry %s is corrupt (%s changed): rebuilding", folder, damaged)
        shutil.rmtree(folder, ignore_errors=True)
        return None
    try:
        return loader(folder)
    except Exception as err:  # any failure to read means the entry can't be trusted
        log.warning("cache entry %s is corrupt (%s): rebuilding", folder, err)
        shutil.rmtree(folder, ignore_errors=True)
        return None


def store_entry(folder: Path, writer: Callable[[Path], None], meta: dict) -> None:
    """Write an entry into a temporary sibling folder, ``meta.json`` last (with each file's
    size and checksum), then rename it. A full or read-only disk only costs a warning: the
    caller keeps what it built."""
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        _remove_stale_temps(folder)
        tmp = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}.{os.getpid()}."))
    except OSError as err:
        log.warning(
            "cannot write the cache entry %s (%s); it will be rebuilt next time", folder, err
        )
        return
    try:
        writer(tmp)
        files = {p.name: _fingerprint(p) for p in sorted(tmp.iterdir()) if p.is_file()}
        meta = {**meta, "format": FORMAT_VERSION, "files": files}
        (tmp / "meta.json").write_text(json.dumps(meta))
        if folder.exists() and _read_json(folder / "meta.json") is None:
            shutil.rmtree(folder)  # an unreadable leftover; a complete one (another process's
        os.rename(tmp, folder)  # build of the same content) makes the rename fail: keep it
    except OSError as err:
        shutil.rmtree(tmp, ignore_errors=True)
        if not (folder / "meta.json").is_file():
            log.warning("cannot write the cache entry %s (%s); it will be rebuilt", folder, err)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _fingerprint(path: Path) -> list:
    """[size, CRC-32] of a file; .npz members carry their own CRC (checked by np.load)."""
    if path.suffix == ".npz":
        return [path.stat().st_size, None]
    crc = 0
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            crc = zlib.crc32(block, crc)
    return [path.stat().st_size, crc]


def _damaged_file(folder: Path, files: dict) -> str | None:
    """The first file of the entry whose size or checksum differs from the recorded one."""
    for name, expected in files.items():
        path = folder / name
        try:
            size = path.stat().st_size
            if size != expected[0] or (expected[1] is not None and _fingerprint(path) != expected):
                return name
        except OSError:
            return name
    return None


def _remove_stale_temps(folder: Path) -> None:
    """Temporary folders of this entry left by runs that were killed (their pid is gone)."""
    for tmp in folder.parent.glob(f".{folder.name}.*"):
        pid = tmp.name[len(folder.name) + 2 :].split(".")[0]
        if not (pid.isdigit() and _alive(int(pid))):
            shutil.rmtree(tmp, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None
