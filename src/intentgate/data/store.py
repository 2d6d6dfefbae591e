"""Atomic commit and verification of a corpus folder.

A build writes every file into a fresh sibling folder ``.NAME.new-<pid>-<token>`` (files get the user's
umask), records the SHA-256 of every data file in ``manifest.json`` (key ``content_sha256``) and swaps
the folder in as one unit: one ``renameat2(RENAME_EXCHANGE)`` where the OS offers it, else two renames
(old → ``.NAME.old-<pid>-<token>``, new → NAME). `recover` undoes an interrupted commit: a kill between
the two renames leaves the old corpus whole in its ``.old`` folder, and the next build or reader renames
it back; stale ``.new`` folders and ``*.tmp`` files are removed.

Every corpus reader calls `verify_corpus` (or `verified_file`): a folder without a manifest, or with a
file whose bytes do not match the manifest, is refused with a one-line `CorpusIntegrityError`.

>>> import tempfile, json
>>> d = Path(tempfile.mkdtemp()) / "c"
>>> commit_corpus(d, {"nominal_scenes.json": lambda p: p.write_text("[]")}, {"schema_version": "1.0"})
>>> sorted(verify_corpus(d)["content_sha256"])
['nominal_scenes.json']
>>> _ = (d / "nominal_scenes.json").write_text('["x"]')
>>> verify_corpus(d)
Traceback (most recent call last):
...
intentgate.data.store.CorpusIntegrityError: ... nominal_scenes.json does not match its manifest hash ...
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import secrets
import shutil
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

MANIFEST = "manifest.json"
#: Files a corpus folder may hold (anything else marks an unrelated folder that a build refuses to replace).
CORPUS_FILES: tuple[str, ...] = ("windows.parquet", "interactions.parquet", "nominal_scenes.json", MANIFEST)
CONTENT_KEY = "content_sha256"  # manifest key: data file name → SHA-256 hex of its bytes
_NEW, _OLD = ".new-", ".old-"


class CorpusIntegrityError(ValueError):
    """A corpus folder is not a committed corpus, or its files do not match its manifest."""


class OutDirError(ValueError):
    """``--out`` of a build names a file or a folder that is not a corpus."""


def _fault(point: str) -> None:
    """Test hook: called at "staged", "between_renames" and "swapped" during `commit_corpus`."""


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


_HASH_CACHE: dict[tuple[str, int, int, int], str] = {}


def _cached_sha256(path: Path) -> str:
    st = path.stat()
    key = (str(path.resolve()), st.st_ino, st.st_size, st.st_mtime_ns)
    if key not in _HASH_CACHE:
        _HASH_CACHE[key] = sha256_file(path)
    return _HASH_CACHE[key]


def _is_stale_tmp(name: str) -> bool:
    return name.startswith(".") and name.endswith(".tmp")


def _siblings(out: Path, kind: str) -> list[Path]:
    prefix = f".{out.name}{kind}"
    if not out.parent.is_dir():
        return []
    return sorted(p for p in out.parent.iterdir() if p.name.startswith(prefix) and p.is_dir())


def _pid_alive(p: Path) -> bool:
    """True when the build that made the staging folder ``p`` (pid in its name) still runs."""
    try:
        pid = int(p.name.rsplit("-", 2)[-2])
    except (IndexError, ValueError):
        return False
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def recover(out: Path) -> list[str]:
    """Finish or undo an interrupted commit of ``out``; returns what was done (one line each).

    A ``.old`` folder with no ``out`` beside it is the previous corpus of a commit killed between its
    renames: it is renamed back. Other ``.old`` / ``.new`` folders of dead builds and stale ``*.tmp``
    files inside ``out`` are removed.
    """
    out = Path(os.path.abspath(out))
    done: list[str] = []
    for p in _siblings(out, _OLD):
        if _pid_alive(p):
            continue
        if not out.exists():
            os.rename(p, out)
            done.append(f"restored the previous corpus from the interrupted commit {p.name}")
        else:
            shutil.rmtree(p, ignore_errors=True)
            done.append(f"removed {p.name}")
    for p in _siblings(out, _NEW):
        if not _pid_alive(p):
            shutil.rmtree(p, ignore_errors=True)
            done.append(f"removed {p.name}")
    if out.is_dir():
        for p in out.iterdir():
            if _is_stale_tmp(p.name) and p.is_file():
                p.unlink()
                done.append(f"removed stale {p.name}")
    return done


def check_out(out: Path) -> None:
    """Refuse an ``out`` that is a file or a non-empty folder that is not a corpus (before any data is read).

    An interrupted earlier commit of ``out`` is undone first (`recover`).
    """
    out = Path(out)
    if not out.parent.exists() or out.parent.is_dir():
        recover(out)
    if out.exists() and not out.is_dir():
        raise OutDirError(f"--out {out} is a file, not a corpus folder")
    if not out.is_dir():
        if out.parent.exists() and not out.parent.is_dir():
            raise OutDirError(f"--out {out}: {out.parent} is a file")
        return
    names = sorted(p.name for p in out.iterdir() if not _is_stale_tmp(p.name))
    if not names:
        return
    extra = [n for n in names if n not in CORPUS_FILES]
    if MANIFEST not in names or extra:
        what = f"files that are not part of a corpus ({', '.join(extra[:5])})" if extra else "no manifest.json"
        raise OutDirError(f"--out {out} is a non-empty folder with {what}; a build replaces the whole folder, "
                          "so give a new or empty folder or an existing corpus")


def _fsync(path: Path) -> None:
    flags = os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) if path.is_dir() else os.O_RDONLY
    try:
        fd = os.open(path, flags)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux ``renameat2(RENAME_EXCHANGE)``); False where unsupported."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    rc = fn(at_fdcwd, os.fsencode(str(a)), at_fdcwd, os.fsencode(str(b)), rename_exchange)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.EXDEV):
        return False
    raise OSError(err, os.strerror(err), str(b))


def write_manifest(folder: Path, manifest: Mapping[str, Any]) -> dict[str, Any]:
    """Write ``folder/manifest.json`` with the SHA-256 of every corpus file present in ``folder``."""
    folder = Path(folder)
    content = {n: sha256_file(folder / n) for n in CORPUS_FILES if n != MANIFEST and (folder / n).is_file()}
    full = {**manifest, CONTENT_KEY: content}
    (folder / MANIFEST).write_text(json.dumps(full, indent=2, sort_keys=False) + "\n")
    return full


def commit_corpus(out: Path, files: Mapping[str, Callable[[Path], object]], manifest: Mapping[str, Any],
                  exchange: bool = True) -> None:
    """Write ``files`` (name → writer of that path) and the manifest into ``out`` as one unit.

    Args:
        out: corpus folder; it is replaced whole (`check_out` must accept it).
        files: data files in `CORPUS_FILES`; each writer writes its file at the path given.
        manifest: manifest content; `CONTENT_KEY` is added.
        exchange: use the atomic exchange where available (False: always the two-rename swap).
    """
    out = Path(os.path.realpath(out))
    check_out(out)
    unknown = [n for n in files if n not in CORPUS_FILES or n == MANIFEST]
    if unknown:
        raise ValueError(f"not corpus data files: {unknown}")
    out.parent.mkdir(parents=True, exist_ok=True)
    token = f"{os.getpid()}-{secrets.token_hex(4)}"
    staged = out.parent / f".{out.name}{_NEW}{token}"
    os.mkdir(staged)  # 0o777 & ~umask, like every file written into it
    try:
        for name, write in files.items():
            write(staged / name)
        write_manifest(staged, manifest)
        for p in staged.iterdir():
            _fsync(p)
        _fsync(staged)
    except BaseException:
        shutil.rmtree(staged, ignore_errors=True)
        raise
    _fault("staged")
    if not out.exists():
        os.rename(staged, out)
    elif exchange and _exchange(staged, out):
        _fault("swapped")
        shutil.rmtree(staged, ignore_errors=True)  # now holds the previous corpus
    else:
        old = out.parent / f".{out.name}{_OLD}{token}"
        os.rename(out, old)
        _fault("between_renames")
        os.rename(staged, out)
        _fault("swapped")
        shutil.rmtree(old, ignore_errors=True)
    _fsync(out.parent)


def verify_corpus(folder: Path) -> dict[str, Any]:
    """The manifest of a committed corpus whose files all match it; raises `CorpusIntegrityError`.

    A commit interrupted between its renames is undone first (`recover`). Missing folder:
    `FileNotFoundError`.
    """
    folder = Path(folder)
    if not folder.exists() and _siblings(Path(os.path.abspath(folder)), _OLD):
        with contextlib.suppress(OSError):
            recover(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"corpus {folder} does not exist (build the corpus first)")
    mpath = folder / MANIFEST
    if not mpath.is_file():
        raise CorpusIntegrityError(f"corpus {folder}: no {MANIFEST}, so not a committed corpus (rebuild it "
                                   "with `intentgate corpus build`)")
    try:
        manifest = json.loads(mpath.read_text())
    except (OSError, ValueError, RecursionError) as exc:
        raise CorpusIntegrityError(f"corpus {folder}: unreadable {MANIFEST} ({type(exc).__name__}); rebuild it "
                                   "with `intentgate corpus build`") from None
    content = manifest.get(CONTENT_KEY) if isinstance(manifest, dict) else None
    if not isinstance(content, dict) or not content:
        raise CorpusIntegrityError(f"corpus {folder}: {MANIFEST} has no {CONTENT_KEY} file hashes (written by an "
                                   "older intentgate or by hand); rebuild it with `intentgate corpus build`")
    present = {p.name for p in folder.iterdir() if p.name in CORPUS_FILES and p.name != MANIFEST}
    unlisted = sorted(present - set(content))
    if unlisted:
        raise CorpusIntegrityError(f"corpus {folder}: {', '.join(unlisted)} not listed in its {MANIFEST} "
                                   "(a mix of two builds?); rebuild it")
    for name, digest in sorted(content.items()):
        if name not in CORPUS_FILES or name == MANIFEST:
            raise CorpusIntegrityError(f"corpus {folder}: {MANIFEST} lists an unknown file {name!r}")
        p = folder / name
        if not p.is_file():
            raise CorpusIntegrityError(f"corpus {folder}: {name} is missing (listed in its {MANIFEST})")
        if _cached_sha256(p) != digest:
            raise CorpusIntegrityError(f"corpus {folder}: {name} does not match its manifest hash (changed after "
                                       "the build, or a mix of two builds); rebuild it")
    return manifest


def verified_file(corpus: str | os.PathLike[str], name: str = "windows.parquet") -> Path:
    """``corpus/name`` (``corpus`` a folder, or the file itself) after `verify_corpus` of its folder."""
    p = Path(corpus)
    folder, fname = (p, name) if p.is_dir() or not p.suffix else (p.parent, p.name)
    if not folder.exists() and not _siblings(Path(os.path.abspath(folder)), _OLD):
        raise FileNotFoundError(f"corpus {str(corpus)!r}: no {name} (build the corpus first)")
    manifest = verify_corpus(folder)
    if fname not in manifest[CONTENT_KEY]:
        raise CorpusIntegrityError(f"corpus {folder}: no {fname} in its {MANIFEST}")
    return folder / fname


__all__ = ["CONTENT_KEY", "CORPUS_FILES", "MANIFEST", "CorpusIntegrityError", "OutDirError", "check_out",
           "commit_corpus", "recover", "verified_file", "verify_corpus", "write_manifest"]
