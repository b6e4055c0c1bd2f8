"""Writing one file whole or not at all: the metrics, run records, model cards and results the commands write.

`write_text_atomic` writes a temporary file beside the target (the same folder, so the same file system), flushes
it to disk and renames it over the target (`os.replace`): a write that fails part way (a full disk, a file-size
limit) or is killed leaves the earlier file as it was, never half of a new one, and its error names the target.
Folders written whole (a dataset, a checkpoint) have their own staging (`data.dataset_io`,
`save_drivecode_folder`).

Standard library only.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path

__all__ = ["write_text_atomic"]


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Replace `path` with a file holding `text` (UTF-8, newlines as given), or leave it as it was.

    A symlink is followed (its target is replaced, as `open(path, "w")` would write it); an existing file keeps
    its mode, a new one gets the umask's.

    Raises:
        `OSError`: the file could not be written; the message names `path` and says it is unchanged.
    """
    target = Path(os.path.realpath(os.fspath(path)))
    tmp = target.with_name(f".{target.name}.{secrets.token_hex(4)}.tmp")
    try:
        # O_EXCL: never another's file; mode 0o666 less the umask, as for open(path, "w").
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        try:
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
