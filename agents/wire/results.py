"""The results channel: an agent's own files sent, in acknowledged chunks, to the run's collector.

In a run on several hosts nobody copies the agents' files by hand: at its end an
agent bundles its files (:func:`bundle`: its whole file, or its parts and end
record when the whole one could not be written) and publishes the bundle in
chunks of at most :data:`CHUNK_BYTES` on its own key :func:`results_key`; the
collector (:mod:`sim.net.collect`) acknowledges each chunk on :func:`ack_key` and
writes the files once every chunk is in and checked. Keys:

- ``hetdat/<run>/results/<i>``: agent ``i``'s chunks (only agent ``i`` may put there);
- ``hetdat/<run>/results-ack/<i>``: the collector's acknowledgements to agent ``i``;
- ``hetdat/<run>/recorder/alive``, ``hetdat/<run>/collector/alive``: the tokens the
  recorder and the collector declare once subscribed (what agents may wait for at
  their start barrier).

A chunk is a msgpack array ``[schema, "chunk", sender, step, t, seq, total, size,
sha256, data]`` and an acknowledgement ``[schema, "ack", agent, seq, total]``:
``step`` and ``t`` are the agent's last step and time, ``size`` and ``sha256``
those of the whole bundle. :func:`decode_chunk` and :func:`decode_ack` never raise:
they return a reason (``malformed``, ``version``, ``size``) for a receiver to count.
"""

from __future__ import annotations

import hashlib
import math
import re
from pathlib import Path
from typing import Any, NamedTuple

import msgpack

from agents.wire.messages import KEY_ROOT, SCHEMA_VERSION

# A router forwards at most 45056 bytes under hetdat/** (router/server.py MAX_PUT_BYTES): a chunk stays far under.
CHUNK_BYTES = 16384
MAX_BUNDLE_BYTES = 256 << 20  # the most one agent may send: a longer claim is refused before anything is kept
_NAMES = r"agent-{i}\.npz|agent-{i}\.part-\d{{6}}\.msgpack|agent-{i}\.end"


def results_key(run: str, agent: int | str) -> str:
    """Agent ``agent``'s results key: ``hetdat/<run>/results/<agent>``."""
    return f"{KEY_ROOT}/{run}/results/{agent}"


def ack_key(run: str, agent: int | str) -> str:
    """Where the collector acknowledges agent ``agent``'s chunks: ``hetdat/<run>/results-ack/<agent>``."""
    return f"{KEY_ROOT}/{run}/results-ack/{agent}"


def recorder_key(run: str) -> str:
    """The token of a subscribed live recorder: ``hetdat/<run>/recorder/alive``."""
    return f"{KEY_ROOT}/{run}/recorder/alive"


def collector_key(run: str) -> str:
    """The token of a subscribed collector: ``hetdat/<run>/collector/alive``."""
    return f"{KEY_ROOT}/{run}/collector/alive"


def file_names_ok(agent_id: int, names: list[str]) -> bool:
    """Whether ``names`` are all names of agent ``agent_id``'s own files (no folder, no other agent's)."""
    pattern = re.compile(_NAMES.format(i=agent_id))
    return bool(names) and all(isinstance(n, str) and pattern.fullmatch(n) for n in names)


def bundle(agent_dir: str | Path, agent_id: int) -> bytes | None:
    """Agent ``agent_id``'s files in ``agent_dir`` as one msgpack map name -> bytes; None if it has none.

    The whole file alone when there is one (it holds all its parts held); else its parts and its end record.
    """
    folder = Path(agent_dir)
    whole = folder / f"agent-{agent_id}.npz"
    if whole.is_file():
        paths = [whole]
    else:
        paths = sorted(folder.glob(f"agent-{agent_id}.part-*.msgpack")) + [folder / f"agent-{agent_id}.end"]
    files = {p.name: p.read_bytes() for p in paths if p.is_file() and file_names_ok(agent_id, [p.name])}
    return msgpack.packb(files, use_bin_type=True) if files else None


def unbundle(agent_id: int, data: bytes) -> dict[str, bytes]:
    """The files of a bundle; ValueError naming what is wrong (not a map of agent ``agent_id``'s file names)."""
    try:
        files = msgpack.unpackb(data, raw=False)
    except (msgpack.UnpackException, ValueError, TypeError) as exc:
        raise ValueError(f"not a bundle of agent files: {exc}") from None
    if not isinstance(files, dict) or not all(isinstance(v, bytes) for v in files.values()):
        raise ValueError("not a bundle of agent files: expected a map of file name to bytes")
    if not file_names_ok(agent_id, list(files)):
        raise ValueError(f"a file name that is not one of agent {agent_id}'s own files: {sorted(files)[:3]}")
    return files


def digest(data: bytes) -> str:
    """The SHA-256 of ``data``, hex: what a chunk says its whole bundle is."""
    return hashlib.sha256(data).hexdigest()


class Chunk(NamedTuple):
    """One chunk of an agent's bundle (module docstring)."""

    sender: int
    step: int
    t: float
    seq: int
    total: int
    size: int
    sha256: str
    data: bytes


def chunks(sender: int, step: int, t: float, data: bytes, size: int = CHUNK_BYTES) -> list[Chunk]:
    """``data`` cut into chunks of at most ``size`` bytes, each naming the whole bundle's size and digest."""
    pieces = [data[i : i + size] for i in range(0, len(data), size)] or [b""]
    sha = digest(data)
    return [Chunk(sender, step, t, n, len(pieces), len(data), sha, p) for n, p in enumerate(pieces)]


def encode_chunk(c: Chunk) -> bytes:
    """The chunk on the wire (module docstring)."""
    return msgpack.packb([SCHEMA_VERSION, "chunk", *c], use_bin_type=True)


def decode_chunk(payload: bytes) -> Chunk | str:
    """The chunk in ``payload``, or why it is refused: ``malformed``, ``version`` or ``size``."""
    try:
        body = msgpack.unpackb(payload, raw=False)
    except (msgpack.UnpackException, ValueError, TypeError):
        return "malformed"
    if not isinstance(body, list) or len(body) != 10 or body[1] != "chunk":
        return "malformed"
    if type(body[0]) is not int or body[0] != SCHEMA_VERSION:
        return "version"
    sender, step, t, seq, total, size, sha, data = body[2:]
    ints = (sender, step, seq, total, size)
    if not all(type(v) is int for v in ints) or not isinstance(t, float | int) or not math.isfinite(t):
        return "malformed"
    if not isinstance(sha, str) or not re.fullmatch(r"[0-9a-f]{64}", sha) or not isinstance(data, bytes):
        return "malformed"
    if step < 0 or not 0 <= seq < total or not 0 <= size <= MAX_BUNDLE_BYTES or len(data) > CHUNK_BYTES:
        return "size"
    if total != max(1, -(-size // CHUNK_BYTES)):
        return "size"  # not the number of chunks its size makes
    return Chunk(sender, step, float(t), seq, total, size, sha, data)


def encode_ack(agent: int, seq: int, total: int) -> bytes:
    """The collector's acknowledgement of chunk ``seq`` of ``total`` of agent ``agent``."""
    return msgpack.packb([SCHEMA_VERSION, "ack", agent, seq, total], use_bin_type=True)


def decode_ack(payload: bytes) -> tuple[int, int, int] | None:
    """``(agent, seq, total)`` of an acknowledgement, or None for anything else."""
    try:
        body: Any = msgpack.unpackb(payload, raw=False)
    except (msgpack.UnpackException, ValueError, TypeError):
        return None
    if not isinstance(body, list) or len(body) != 5 or body[:2] != [SCHEMA_VERSION, "ack"]:
        return None
    if not all(type(v) is int for v in body[2:]):
        return None
    return body[2], body[3], body[4]
