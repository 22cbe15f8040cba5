"""An agent's own trajectory file, written as the agent goes and readable after it was killed.

While it runs, an agent flushes what it recorded since its last flush to a part
file ``agent-<id>.part-<n>.msgpack`` (at least once a second of wall time): the
new samples and log entries (:data:`SERIES`), and a snapshot of everything else
it knows (counters, link counts, status ``running``). Each part is written
atomically (temporary file, then ``os.replace``), so a SIGKILL loses at most what
was recorded since the last flush. A part is msgpack, not ``.npz``: it is
written in the step loop, and an ``.npz`` of the agent's fifty arrays costs
milliseconds (a zip entry per array), a realtime step's whole budget. When the agent ends it writes the whole file
``agent-<id>.npz`` and removes its parts.

:func:`load_agent_file` reads either: the whole file if there is one, else the
parts joined, with status ``lost`` when the last part still says ``running``.
:func:`stepped_fields` reads what the agent kept of every step (its largest
``|theta_hat|``, its first value beyond the divergence bound), refusing it whole
when malformed.
"""

from __future__ import annotations

import math
import re
import zipfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any, NamedTuple

import msgpack
import numpy as np

from agents.model.stepper import DIVERGED_ABS, QUANTITIES
from agents.wire.atomic import atomic_path

# Arrays that grow along their first axis as the agent runs: a part holds only its new rows.
SERIES = ("t", "x", "v", "theta_hat", "p", "q", "latency", "lateness", "ages", "start_error")
RUNNING = "running"  # the status of a part: the agent had not ended when it was written
LOST = "lost"  # what a reader makes of a run that ended without its whole file
_PART = re.compile(r"agent-(-?\d+)\.part-(\d+)\.msgpack$")
_WHOLE = re.compile(r"agent-(-?\d+)\.npz$")


def agent_path(agent_dir: str | Path, agent_id: int) -> Path:
    """The whole file of agent ``agent_id``."""
    return Path(agent_dir) / f"agent-{agent_id}.npz"


def part_path(agent_dir: str | Path, agent_id: int, n: int) -> Path:
    """Part ``n`` of agent ``agent_id``'s file."""
    return Path(agent_dir) / f"agent-{agent_id}.part-{n:06d}.msgpack"


def parts_of(agent_dir: str | Path, agent_id: int) -> list[tuple[int, Path]]:
    """Agent ``agent_id``'s part files, (number, path) in order."""
    out = []
    for p in Path(agent_dir).glob(f"agent-{agent_id}.part-*.msgpack"):
        m = _PART.match(p.name)
        if m and int(m.group(1)) == agent_id:
            out.append((int(m.group(2)), p))
    return sorted(out)


def agent_ids(agent_dir: str | Path) -> list[int]:
    """Ids of the agents with a whole file or a part in ``agent_dir``, ascending."""
    ids = set()
    for p in Path(agent_dir).glob("agent-*"):
        m = _WHOLE.match(p.name) or _PART.match(p.name)
        if m:
            ids.add(int(m.group(1)))
    return sorted(ids)


def _atomic_write(path: Path, write: Any) -> None:
    """Call ``write(fh)`` on a temporary file beside ``path``, then move it onto ``path``.

    Raises
    ------
    OSError
        The write failed (disk full, permission); see :func:`agents.wire.atomic.atomic_path`.
    """
    with atomic_path(path, parents=True) as tmp, open(tmp, "wb") as fh:
        write(fh)


def write_npz(path: Path, arrays: dict[str, Any]) -> None:
    """Write ``arrays`` to ``path`` (``.npz``) atomically (see :func:`_atomic_write` for errors)."""
    _atomic_write(path, lambda fh: np.savez(fh, **arrays))


def pack(arrays: dict[str, Any]) -> bytes:
    """``arrays`` (numpy arrays and scalars) as msgpack: each value as [dtype, shape, bytes]."""
    body = {}
    for k, v in arrays.items():
        a = np.asarray(v)  # tobytes() is C order whatever the layout; ascontiguousarray would make 0-d 1-d
        body[k] = [a.dtype.str, list(a.shape), a.tobytes()]
    return msgpack.packb(body, use_bin_type=True)


def unpack(data: bytes) -> dict[str, Any]:
    """The arrays of :func:`pack`, 0-d ones as numpy scalars; ValueError if ``data`` is not such a part."""
    try:
        body = msgpack.unpackb(data, raw=False)
        out = {}
        for k, (dtype, shape, raw) in body.items():
            a = np.frombuffer(raw, dtype=np.dtype(dtype)).reshape(shape)
            out[k] = a[()] if a.ndim == 0 else a
        return out
    except (msgpack.UnpackException, ValueError, TypeError, AttributeError) as exc:
        raise ValueError(f"not an agent part file: {exc}") from None


def write_part(path: Path, arrays: dict[str, Any]) -> None:
    """Write one part (:func:`pack`) atomically (see :func:`_atomic_write` for errors)."""
    data = pack(arrays)
    _atomic_write(path, lambda fh: fh.write(data))


def describe_write_error(exc: OSError) -> str:
    """One line for a failed write: ``cannot write PATH: REASON``."""
    return f"cannot write {exc.filename or 'the agent file'}: {exc.strerror or exc}"


def write_whole(agent_dir: str | Path, agent_id: int, arrays: dict[str, Any]) -> Path:
    """Write agent ``agent_id``'s whole file, then remove its parts (the whole file holds all they held)."""
    path = agent_path(agent_dir, agent_id)
    write_npz(path, arrays)
    for _, p in parts_of(agent_dir, agent_id):
        p.unlink(missing_ok=True)
    return path


def _read(path: Path) -> dict[str, Any] | None:
    try:
        if path.suffix == ".msgpack":
            return unpack(path.read_bytes())
        with path.open("rb") as fh, np.load(fh, allow_pickle=False) as z:  # np.load leaks a file it cannot read
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):  # a file that is not a zip is no agent file
        return None


def join_parts(parts: Iterable[dict[str, Any]]) -> dict[str, Any] | None:
    """One agent file from its parts in order: the series joined, everything else from the last part."""
    parts = list(parts)
    if not parts:
        return None
    out = dict(parts[-1])
    for key in SERIES:
        pieces = [p[key] for p in parts if key in p]
        if pieces:
            out[key] = np.concatenate(pieces, axis=0)
    return out


def load_agent_file(agent_dir: str | Path, agent_id: int) -> dict[str, Any] | None:
    """Agent ``agent_id``'s arrays: its whole file, else its parts joined, else None.

    An agent that ended without its whole file (it was killed, or the write
    failed) is read from its parts; if the last of them says ``running``, its
    status is :data:`LOST` and ``detail`` says up to when it is covered.
    Unreadable parts are skipped.
    """
    whole = _read(agent_path(agent_dir, agent_id))
    if whole is not None:
        return whole
    f = join_parts(p for _, path in parts_of(agent_dir, agent_id) if (p := _read(path)) is not None)
    if f is None:
        return None
    if str(f.get("status")) == RUNNING:
        t = f.get("t", np.zeros(0))
        upto = f"t = {float(t[-1]):g} s" if len(t) else "no sample"
        f["status"] = np.str_(LOST)
        f["detail"] = np.str_(f"the agent ended without writing its file; its samples up to its last flush ({upto})")
    return f


class Stepped(NamedTuple):
    """What an agent file says of every step (:mod:`agents.node.stepwatch`), checked.

    Attributes
    ----------
    theta_hat_max : ndarray, shape (n_theta,), or None
        The largest ``|theta_hat|`` up to the agent's first state beyond the bound.
    first_bad : (step, quantity, component) or None
        Its first value beyond the bound (``quantity`` indexes :data:`agents.model.stepper.QUANTITIES`).
    log : ndarray, shape (m, 1 + n_theta), or None
        Rows ``[step, max...]`` where the max rose over the agent's last steps (whole files only).
    problem : str or None
        What is wrong with the fields, naming them; then every field is None, as for a file without them.
    """

    theta_hat_max: np.ndarray | None
    first_bad: tuple[int, int, int] | None
    log: np.ndarray | None
    problem: str | None


def stepped_fields(f: dict[str, Any], n_theta: int, dim: int, algorithm: int) -> Stepped:
    """Agent file ``f``'s ``theta_hat_max``, ``first_bad`` and ``theta_hat_max_log``, refused whole if malformed.

    A file without them (an older agent's) gives None everywhere and no problem. A
    malformed or hostile one (a wrong type or shape, a value out of range, a log that is
    not the running max) gives None everywhere and ``problem``: one line naming the field.
    """
    none = Stepped(None, None, None, None)
    if "theta_hat_max" not in f or "first_bad" not in f:
        return none
    try:
        return _checked(f, n_theta, dim, algorithm)
    except ValueError as exc:
        return none._replace(problem=str(exc))


def _checked(f: dict[str, Any], n_theta: int, dim: int, algorithm: int) -> Stepped:
    steps = np.asarray(f.get("steps_done", -1))
    last = int(steps) if steps.shape == () and steps.dtype.kind in "iu" and steps >= 0 else math.inf
    top = np.asarray(f["theta_hat_max"])
    if top.dtype.kind != "f" or top.shape != (n_theta,) or not (np.isfinite(top) & (top >= 0)).all():
        raise ValueError(f"theta_hat_max: expected {n_theta} finite values >= 0, got {top.dtype} {top.shape}")
    bad = np.asarray(f["first_bad"])
    if bad.dtype.kind not in "iu" or bad.shape != (3,):
        raise ValueError(f"first_bad: expected 3 integers (step, quantity, component), got {bad.dtype} {bad.shape}")
    step, qty, comp = (int(c) for c in bad)
    first: tuple[int, int, int] | None = None
    if (step, qty, comp) != (-1, -1, -1):
        allowed = [q for q in range(len(QUANTITIES)) if (q != 2 or n_theta) and (q < 3 or algorithm == 2)]
        width = n_theta if qty == 2 else dim
        if not (0 <= step <= last and qty in allowed and 0 <= comp < width):
            raise ValueError(f"first_bad: ({step}, {qty}, {comp}) is no step, quantity and component of this agent")
        first = (step, qty, comp)
    log = f.get("theta_hat_max_log")
    if log is not None:
        log = np.asarray(log)
        if log.dtype.kind != "f" or log.ndim != 2 or log.shape[1] != 1 + n_theta or not len(log):
            raise ValueError(f"theta_hat_max_log: expected rows of 1 + {n_theta} floats, got {log.dtype} {log.shape}")
        k, vals = log[:, 0], log[:, 1:]
        ok = np.isfinite(log).all() and (k >= 0).all() and (k == np.floor(k)).all() and (k <= last).all()
        ok = ok and (np.diff(k) > 0).all() and (np.diff(vals, axis=0) >= 0).all() and (vals >= 0).all()
        if not ok or not np.array_equal(vals[-1], top) or (vals > DIVERGED_ABS).any():
            raise ValueError("theta_hat_max_log: not a running max ending at theta_hat_max (steps ascending)")
    return Stepped(top.astype(float), first, None if log is None else log.astype(float), None)
