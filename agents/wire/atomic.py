"""One atomic file writer for every file the project writes: agent files, run outputs, recordings, sweeps.

A file is written under a temporary name beside its target and moved onto it with
``os.replace``, so a crash, a SIGKILL or a full disk leaves the target as it was
before, never half written. It does no other I/O and imports nothing of the project,
so both the agent process and ``sim/`` use it.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path


def shared_mode() -> int:
    """The mode a file created by ``open`` would have under the process's umask (0o644 under 022)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


@contextmanager
def atomic_path(path: str | os.PathLike[str], *, share: bool = False, parents: bool = False) -> Iterator[str]:
    """Yield a temporary file name beside ``path``; when the block ends without error, move it onto ``path``.

    Parameters
    ----------
    path
        The file meant.
    share
        Give the file the mode the umask allows (as ``open`` would); otherwise it keeps
        the private mode (0o600) of ``tempfile.mkstemp``.
    parents
        Create the missing folders above ``path`` first.

    Raises
    ------
    OSError
        The write failed (disk full, permission); its ``filename`` is ``path`` (not the
        temporary name), and ``path`` is as it was before. The temporary file is removed.
    """
    target = Path(path)
    tmp = ""
    try:
        if parents:
            target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
        os.close(fd)
        yield tmp
        if share:
            os.chmod(tmp, shared_mode())
        os.replace(tmp, target)
    except OSError as exc:  # named after the file meant, not the temporary one
        raise OSError(exc.errno, exc.strerror or str(exc), str(target)) from exc
    finally:
        if tmp:
            # a failed cleanup must not hide the error that made it necessary
            with suppress(OSError):
                os.unlink(tmp)


def write_atomic(
    path: str | os.PathLike[str], data: bytes | str, *, share: bool = False, parents: bool = False
) -> None:
    """Write ``data`` (bytes, or text as UTF-8) to ``path`` atomically; see :func:`atomic_path`."""
    raw = data.encode() if isinstance(data, str) else data
    with atomic_path(path, share=share, parents=parents) as tmp, open(tmp, "wb") as fh:
        fh.write(raw)
