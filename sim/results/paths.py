"""Where a run's outputs go: the folder a scenario's name gives, and a check that it can hold them.

The scenario's ``name`` is a label (it is printed and written to ``summary.json``
as given), so it may hold anything; the default output folder takes a safe form
of it (:func:`safe_name`), which can never leave ``out/``. ``hetdat sim``,
``hetdat run`` and ``hetdat demo`` all resolve their folder with
:func:`output_dir`, which creates it and writes a probe file in it before the
run starts, so a folder that cannot hold the outputs is one line, not a run
whose results are lost at the end.
"""

from __future__ import annotations

import errno
import os
import re
import tempfile
from pathlib import Path

from sim.scenario.fields import ScenarioError

DEFAULT_ROOT = Path("out")
# Long enough for any sensible label, short enough that ``<name>-run`` fits a file name (255 bytes).
MAX_NAME = 100
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]")


class OutputError(ScenarioError):
    """A folder or file the outputs cannot be written to; one line naming the path and the fix."""


def safe_name(name: str) -> str:
    """``name`` as one safe path component: ASCII letters, digits, ``-``, ``_`` and ``.``.

    Anything else becomes ``-``; leading dots and dashes are dropped (no hidden folder, no
    ``..``, nothing a shell reads as an option); the result is cut to :data:`MAX_NAME`
    characters, and an empty result is ``"scenario"``.

    Examples
    --------
    >>> safe_name("../../x")
    'x'
    >>> safe_name("paper example/2")
    'paper-example-2'
    """
    out = _UNSAFE.sub("-", name).lstrip(".-")[:MAX_NAME]
    return out or "scenario"


def default_out(name: str, suffix: str = "") -> Path:
    """The default output folder of a scenario named ``name``: ``out/<safe name><suffix>``."""
    return DEFAULT_ROOT / f"{safe_name(name)}{suffix}"


def output_dir(out: str | Path | None, name: str, suffix: str = "") -> Path:
    """Resolve, create and check the output folder of a run.

    Parameters
    ----------
    out : str or Path, optional
        The ``--out`` folder; None for :func:`default_out` of ``name``.
    name : str
        The scenario's name.
    suffix : str
        Appended to the default folder's name (``"-run"`` for networked runs).

    Returns
    -------
    Path
        The folder, which exists and accepts a new file.

    Raises
    ------
    OutputError
        If it is a file, cannot be created (a file on the way, a read-only or
        virtual file system, a name too long) or does not accept a new file.
    """
    path = Path(out) if out is not None else default_out(name, suffix)
    what = f"--out {str(path)!r}" if out is not None else f"output folder {str(path)!r} (from the scenario's name)"
    fix = "give --out a folder you can write to"
    if path.exists() and not path.is_dir():
        raise OutputError(f"{what}: is a file, not a folder; {fix} (it is created if missing)")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        blocker = _file_on_the_way(path)
        if blocker is not None:
            raise OutputError(f"{what}: {str(blocker)!r} is a file, so no folder can be made in it; {fix}") from None
        raise OutputError(f"{what}: cannot create the folder ({_reason(exc)}); {fix}") from None
    try:
        fd, probe = tempfile.mkstemp(dir=path, prefix=".hetdat-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise OutputError(f"{what}: cannot write in the folder ({_reason(exc)}); {fix}") from None
    return path


def write_error(path: str | Path, exc: OSError) -> OutputError:
    """The one-line error of a failed write of output file ``path`` (the files written before it are whole)."""
    return OutputError(
        f"{str(path)!r}: cannot write it ({_reason(exc)}); the files written before it are complete. "
        "Free some space or give --out a folder you can write to"
    )


def _reason(exc: OSError) -> str:
    """``strerror`` and the errno's name, e.g. ``No space left on device, ENOSPC``."""
    name = errno.errorcode.get(exc.errno or 0)
    text = exc.strerror or type(exc).__name__
    return f"{text}, {name}" if name else text


def _file_on_the_way(path: Path) -> Path | None:
    """The nearest existing ancestor of ``path`` (or ``path``) that is not a folder; None if there is none."""
    for p in (path, *path.parents):
        if p.exists() or p.is_symlink():
            return None if p.is_dir() else p
    return None
