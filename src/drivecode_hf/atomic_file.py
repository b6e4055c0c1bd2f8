"""Writing one file whole or not at all: the metrics, run records, model cards and results the commands write.

`write_text_atomic` writes a temporary file beside the target (the same folder, so the same file system), flushes
it to disk and renames it over the target (`os.replace`): a write that fails part way (a full disk, a file-size
limit) or is killed leaves the earlier file as it was, never half of a new one, and its error names the target.
Folders written whole (a dataset, a checkpoint) have their own staging (`data.dataset_io`,
`save_drivecode_folder`).

A temporary name holds its writer (`writer_tag`: `PID@HOST`), and the writer holds a lock on it (`fcntl.flock`)
while it writes. A writer killed outright (`kill -9`, a power cut) leaves its temporary file or folder; the next
write into the same place removes it (`remove_stale`, saying so) once it is provably no one's: written on this host
by a process that no longer runs, and locked by none (a lock also guards a writer of another process space or
machine under the same host name). Anything else is left as it is.

Standard library only.
"""

from __future__ import annotations

import os
import re
import secrets
import shutil
import socket
import sys
from collections.abc import Callable
from pathlib import Path

__all__ = ["draw_staged", "hold_lock", "remove_stale", "write_text_atomic", "writer_tag"]


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname())[:63] or "localhost"


def writer_tag() -> str:
    """`PID@HOST` of this process, for the names of the temporary files and folders it writes (`remove_stale`)."""
    return f"{os.getpid()}@{_host()}"


def hold_lock(path: str | os.PathLike) -> int | None:
    """An open descriptor of the file or folder `path` holding an exclusive `flock` (released when it is closed or
    the process ends), or None where locks are not available (Windows, some network file systems)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        return None
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    return fd


def _provably_stale(path: Path, pid: int, host: str) -> bool:
    """Whether the writer `pid` on `host` of `path` is gone: this host's, no such process runs, and no lock is held
    on `path` (`hold_lock` succeeds)."""
    if os.name != "posix" or host != _host() or pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
        return False  # (it runs: perhaps another process that took the number since, but never a guess)
    except ProcessLookupError:
        pass
    except OSError:  # (PermissionError: another user's running process)
        return False
    try:
        fd = hold_lock(path)
    except OSError:  # (gone meanwhile)
        return False
    if fd is None:
        return False
    os.close(fd)
    return True


def remove_stale(
    folder: str | os.PathLike, prefix: str, suffix: str = "", keep: Callable[[Path], str | None] | None = None
) -> list[Path]:
    """Remove the entries of `folder` named `{prefix}{writer_tag()}.{8 random characters}{suffix}` whose writer is provably gone
    (`_provably_stale`): what a killed write left. Each removal is reported on stderr. `keep(path)`: a reason to
    keep one all the same (it may hold a finished result), reported instead.

    Returns the paths removed.
    """
    # (the random part: `secrets.token_hex(4)`'s or `tempfile.mkdtemp`'s 8 characters)
    pattern = re.compile(re.escape(prefix) + r"(\d+)@([A-Za-z0-9-]+)\.\w{8}" + re.escape(suffix) + r"\Z")
    removed = []
    try:
        names = sorted(os.listdir(folder))
    except OSError:
        return removed
    for name in names:
        match = pattern.match(name)
        path = Path(folder, name)
        if match is None or not _provably_stale(path, int(match[1]), match[2]):
            continue
        why = keep(path) if keep is not None else None
        left = (
            f"{path}: left by process {match[1]} of this host, which no longer runs (a write killed midway)"
        )
        if why:
            print(f"note: {left}; kept: {why}", file=sys.stderr)
            continue
        try:
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
            else:
                path.unlink()
        except FileNotFoundError:  # (another writer removed it first)
            continue
        print(f"note: {left}; removed it", file=sys.stderr)
        removed.append(path)
    return removed


def draw_staged(
    folder: str | os.PathLike, name: str, draw: Callable[[Path], object], who: str
) -> Path | None:
    """Draw the file `folder/name` into a temporary file beside it (`draw(path)`, which returns None when it draws
    nothing), for the caller to put in place (`os.replace`) once the results it shows are written; a killed run's
    temporary file is removed first (`remove_stale`). A `draw` that raises is a `RuntimeWarning` naming `who` and
    the file, and its partial temporary file is removed: the results matter more than a picture of them.

    Returns the temporary file, or None when nothing was drawn.
    """
    import warnings

    folder = Path(folder)
    remove_stale(folder, f".{name}.", ".tmp.png")
    tmp = folder / f".{name}.{writer_tag()}.{secrets.token_hex(4)}.tmp.png"
    try:
        made = draw(tmp)
    except Exception as err:
        warnings.warn(
            f"{who}: {folder / name} not drawn ({type(err).__name__}: {err}); the results are written",
            RuntimeWarning,
            stacklevel=3,
        )
        made = None
    if made is None:
        tmp.unlink(missing_ok=True)
        return None
    return tmp


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Replace `path` with a file holding `text` (UTF-8, newlines as given), or leave it as it was.

    A symlink is followed (its target is replaced, as `open(path, "w")` would write it); an existing file keeps
    its mode, a new one gets the umask's.

    Raises:
        `OSError`: the file could not be written; the message names `path` and says it is unchanged.
    """
    target = Path(os.path.realpath(os.fspath(path)))
    remove_stale(target.parent, f".{target.name}.", ".tmp")
    tmp = target.with_name(f".{target.name}.{writer_tag()}.{secrets.token_hex(4)}.tmp")
    try:
        # O_EXCL: never another's file; mode 0o666 less the umask, as for open(path, "w").
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        try:
            _lock(fd)
            with open(fd, "w", encoding="utf-8", newline="") as handle:
                if target.is_file():
                    os.chmod(tmp, target.stat().st_mode & 0o7777)
                handle.write(text)
                handle.flush()
                # On disk before the rename publishes it (a power cut leaves no hole).
                os.fsync(handle.fileno())
            os.replace(tmp, target)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    except OSError as err:
        message = f"cannot write {path} ({err.strerror or err}); the file there, if any, is as it was"
        raise (OSError(err.errno, message) if err.errno else OSError(message)) from err
    # The rename itself on disk; a file system that cannot sync a folder keeps it anyway.
    if os.name == "posix":
        try:
            fd = os.open(target.parent, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError:
            pass
    return target


def _lock(fd: int) -> None:
    """Lock the open temporary file `fd` while it is written (`remove_stale` leaves a locked one alone)."""
    try:
        import fcntl

        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except (ImportError, OSError):  # (no locks here: the name's PID@HOST still guards it)
        pass
