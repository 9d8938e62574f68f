"""Safe outputs and inputs: every file mjxnav writes, every folder it claims or locks, and every
JSON document a user may have edited goes through here.

- `atomic_write` / `atomic_output`: a temporary file in the same folder, fsync, rename; the
  target must be absent or a regular file that may be replaced (never a symbolic link, a folder,
  a device, a pipe or a socket; `may_replace` says which existing files are ours); the temporary
  file is removed when anything fails, so a full disk leaves the old file or nothing.
- `claim_folder`: the first free name of a series, taken with an atomic mkdir.
- `lock_folder`: an exclusive `flock` on FOLDER/.lock, opened with O_NOFOLLOW and never truncated
  unless it holds our own holder line.
- `open_append`: a log opened for appending, symbolic links and special files refused.
- `load_json`: JSON with a nesting limit and no NaN or Infinity, one-line errors.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import socket
import stat
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

MAX_JSON_DEPTH = 32
"""Deepest nesting of lists and objects `load_json` accepts (mjxnav's own files nest 4 deep)."""

LOCK_FILE = ".lock"

_UMASK = os.umask(0)
os.umask(_UMASK)


class UnsafeOutput(OSError):
    """An output that must not be written: a symbolic link, a folder, a special file, or a file
    mjxnav did not write. An OSError, so every command's one-line OSError report covers it."""


class LockHeld(OSError):
    """A folder's lock is held by another process; `holder` says which, when it is known."""

    def __init__(self, folder: Path, holder: str):
        super().__init__(f"{folder} is in use by another process ({holder})")
        self.folder, self.holder = folder, holder


class BadJSON(ValueError):
    """A JSON document that does not parse, nests too deeply or holds NaN / Infinity; `reason`
    says what is wrong without naming the file."""

    def __init__(self, message: str, reason: str = ""):
        super().__init__(message)
        self.reason = reason or message


# ----------------------------------------------------------------------------- outputs


def check_output(path: str | Path, may_replace: Callable[[Path], bool] | None = None) -> Path:
    """`path`, or UnsafeOutput if it exists as anything but a regular file, or as a regular file
    that `may_replace` (if given) does not accept. The parent's own symbolic links are followed:
    only the last component is the output."""
    path = Path(path)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return path
    if stat.S_ISLNK(st.st_mode):
        raise UnsafeOutput(f"{path} is a symbolic link: refusing to write through it")
    if stat.S_ISDIR(st.st_mode):
        raise UnsafeOutput(f"{path} is a folder: name a file to write")
    if not stat.S_ISREG(st.st_mode):
        raise UnsafeOutput(f"{path} is a special file (a device, pipe or socket): refusing to "
                           "replace it")
    if may_replace is not None and not may_replace(path):
        raise UnsafeOutput(f"{path} exists and was not written by this command: refusing to "
                           "replace it (remove it or name another file)")
    return path


def _fsync_folder(folder: Path) -> None:
    with contextlib.suppress(OSError):  # not every file system can sync a folder
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_output(path: str | Path, may_replace: Callable[[Path], bool] | None = None
                  ) -> Iterator[Path]:
    """A temporary path beside `path` (same suffix, so writers that pick a format by it still
    do) for the body to write; on success it is synced and renamed onto `path`, on failure
    removed. The target is checked (`check_output`) before and again just before the rename."""
    path = check_output(path, may_replace)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}")
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp creates 0600; give the usual file mode
        yield tmp
        if tmp.is_symlink() or not tmp.is_file():
            raise UnsafeOutput(f"the temporary file {tmp} was replaced while writing {path}")
        fd = os.open(tmp, os.O_RDONLY | os.O_NOFOLLOW)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        check_output(path, may_replace)
        os.replace(tmp, path)
        _fsync_folder(path.parent)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write(path: str | Path, data: bytes,
                 may_replace: Callable[[Path], bool] | None = None) -> Path:
    """Write bytes to `path` atomically (see `atomic_output`); return the path."""
    with atomic_output(path, may_replace) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
    return Path(path)


def atomic_write_json(path: str | Path, obj: Any,
                      may_replace: Callable[[Path], bool] | None = None) -> Path:
    return atomic_write(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode(), may_replace)


def open_append(path: str | Path):
    """A text file opened for appending (created if absent), refusing a symbolic link or a
    special file."""
    path = Path(path)
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o666)
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise UnsafeOutput(f"{path} is a special file: refusing to write to it")
    return os.fdopen(fd, "a")


def claim_folder(names: Iterable[Path]) -> Path:
    """The first of `names` that this process creates with an atomic mkdir (parents made as
    needed): two processes never claim the same one. FileExistsError if every name is taken."""
    for folder in names:
        folder = Path(folder)
        folder.parent.mkdir(parents=True, exist_ok=True)
        try:
            folder.mkdir()
            return folder
        except FileExistsError:
            continue
    raise FileExistsError("every candidate folder exists")


# ------------------------------------------------------------------------------- locks

_HOLDER = re.compile(r"pid \d+ on \S+\n?")
_locks: dict[str, Any] = {}  # resolved folder -> its open, locked file


def lock_folder(folder: str | Path) -> None:
    """Hold an exclusive lock on FOLDER/.lock until `unlock_folder` or the process ends (the OS
    releases it however the process dies). The lock file is opened with O_NOFOLLOW (a symbolic
    link is refused, UnsafeOutput), must be a regular file with one link, and is rewritten with
    this process's holder line only when empty or holding another such line. LockHeld if
    another process holds it; OSError if the folder is not writable."""
    folder = Path(folder)
    path = folder / LOCK_FILE
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o666)
    except OSError:
        if os.path.islink(path):
            raise UnsafeOutput(f"{path} is a symbolic link: refusing to use it as a lock") from None
        raise
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
        os.close(fd)
        raise UnsafeOutput(f"{path} is not a plain lock file (a special file or a hard link): "
                           "refusing to use it")
    f = os.fdopen(fd, "r+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        holder = f.read(200).strip() or "another process"
        f.close()
        raise LockHeld(folder, holder) from None
    f.seek(0)
    text = f.read(200)
    if text and not _HOLDER.fullmatch(text):
        f.close()
        raise UnsafeOutput(f"{path} holds something other than an mjxnav lock: refusing to "
                           "overwrite it")
    f.seek(0)
    f.truncate()
    f.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
    f.flush()
    _locks[str(folder.resolve())] = f


def unlock_folder(folder: str | Path) -> None:
    f = _locks.pop(str(Path(folder).resolve()), None)
    if f is not None:
        f.close()  # closing the file releases the lock


# -------------------------------------------------------------------------------- JSON


def _reject_constant(name: str):
    raise BadJSON(f"holds {name}, not a finite number")


def _bad(what: str, reason: str) -> BadJSON:
    return BadJSON(f"{what} {reason}", reason)


def json_depth(obj: Any) -> int:
    """Nesting depth of lists and objects (0 for a scalar), without recursion."""
    deepest, stack = 0, [(obj, 1)]
    while stack:
        x, d = stack.pop()
        if isinstance(x, dict):
            x = list(x.values())
        if isinstance(x, list):
            deepest = max(deepest, d)
            stack.extend((v, d + 1) for v in x if isinstance(v, (dict, list)))
    return deepest


def parse_json(text: str | bytes, what: str, max_depth: int = MAX_JSON_DEPTH,
               finite: bool = True) -> Any:
    """A JSON document; BadJSON (one line naming `what`) if it does not parse, holds NaN or
    Infinity (unless `finite` is False: metrics may), or nests deeper than `max_depth`."""
    try:
        doc = json.loads(text, parse_constant=_reject_constant if finite else None)
    except BadJSON as e:
        raise _bad(what, str(e)) from None
    except RecursionError:
        raise _bad(what, f"nests too deeply (more than {max_depth} levels)") from None
    except ValueError as e:
        raise _bad(what, f"is not valid JSON ({str(e).splitlines()[0][:120]})") from None
    if json_depth(doc) > max_depth:
        raise _bad(what, f"nests too deeply (more than {max_depth} levels)")
    return doc


def load_json(path: str | Path, max_depth: int = MAX_JSON_DEPTH, object_only: bool = True,
              finite: bool = True) -> Any:
    """`parse_json` of a file; BadJSON also when it cannot be read or (with `object_only`) is
    not a JSON object."""
    path = Path(path)
    try:
        text = path.read_bytes()
    except OSError as e:
        raise BadJSON(f"cannot read {path}: {e.strerror or e}", f"cannot be read ({e.strerror or e})") from None
    doc = parse_json(text, str(path), max_depth, finite)
    if object_only and not isinstance(doc, dict):
        raise _bad(str(path), "is not a JSON object")
    return doc
