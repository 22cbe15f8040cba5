"""One agent's record of its own run and its own file: samples, per-step logs, the periodic flush, the final write.

Each agent keeps its own trajectory file, so a run's result never depends on the
recorder (:mod:`agents.wire.agentfile`): every ``flush_s`` (1 s) of stepping it
flushes what it recorded since to a part file, and when it finishes, fails or is
stopped by SIGTERM/SIGINT it writes the whole ``agent-<id>.npz`` (atomically:
temporary file, then ``os.replace``). A SIGKILL loses what came after the last
flush; a failed write (a full disk) is one line naming the file, and the parts
already written stay readable.

A failed write is a fault the run's summary names (``faults.write_errors``): the
agent reserves, before it steps, a small *end record* beside its file
(``agent-<id>.end``, :data:`END_BYTES` written in full, so that writing it again
in place needs no new space on a full disk) and, when its whole file cannot be
written, puts there how it ended and every write that failed (what, errno),
so that the launcher assembles its part files as the run it was, not a lost agent
(:func:`read_end_record`). A whole file written removes the record.

A rejoining realtime agent (``--rejoin``) takes up its earlier file here
(:meth:`Trajectory.resume`).
"""

from __future__ import annotations

import errno as errnos
import json
import math
import os
import resource
import time
from array import array
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from agents.model.spec import AgentSpec
from agents.model.stepper import AgentStepper
from agents.node.endings import Diverged, NodeError
from agents.node.incoming import Counters, link_ends
from agents.node.receiver import Receiver
from agents.node.settings import NodeSettings
from agents.node.stepwatch import StepWatch
from agents.transport.interface import Transport
from agents.wire.agentfile import (
    RUNNING,
    SERIES,
    agent_path,
    describe_write_error,
    load_agent_file,
    part_path,
    parts_of,
    stepped_fields,
    write_part,
    write_whole,
)

END_BYTES = 4096  # the end record's fixed size: how the agent ended, and up to a few failed writes


def end_path(agent_dir: str | Path, agent_id: int) -> Path:
    """Where agent ``agent_id``'s end record is (see the module's docstring)."""
    return Path(agent_dir) / f"agent-{agent_id}.end"


def write_error_entry(exc: OSError, what: str) -> dict[str, Any]:
    """One ``faults.write_errors`` entry of a failed write: ``what``, ``errno`` (its name) and ``reason``."""
    code = exc.errno
    return {
        "what": what,
        "errno": errnos.errorcode.get(code, str(code)) if code is not None else None,
        "reason": exc.strerror or type(exc).__name__,
    }


def read_end_record(agent_dir: str | Path, agent_id: int) -> dict[str, Any] | None:
    """The end record agent ``agent_id`` left (``status``, ``detail``, ``steps_done``, ``write_errors``), or None.

    None when there is none, it is only the reservation, or it cannot be read.
    """
    try:
        raw = end_path(agent_dir, agent_id).read_bytes().strip()
        rec = json.loads(raw) if raw else None
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) and "status" in rec else None


def cpu_time() -> float:
    """CPU time of this process so far (all its threads, user and system), in seconds."""
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def max_rss_mb() -> float:
    """Peak resident memory of this process, in MB (Linux reports kB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class Trajectory:
    """What one agent records of its run, and its file (:func:`agents.wire.agentfile.write_whole`, part files).

    Parameters
    ----------
    spec : AgentSpec
    settings : NodeSettings
    stepper : AgentStepper
        The agent's state, sampled and snapshotted.
    counters : Counters
    receiver : Receiver
        Its links' counts and logs go into the file.
    transport : Transport
        Its router outages go into the file.
    say : callable
        Where a failed flush is said, once.
    """

    def __init__(
        self,
        spec: AgentSpec,
        settings: NodeSettings,
        stepper: AgentStepper,
        counters: Counters,
        receiver: Receiver,
        transport: Transport,
        say: Callable[[str], None],
    ) -> None:
        self._spec, self._settings, self._stepper = spec, settings, stepper
        self._counters, self._receiver, self._transport, self._say = counters, receiver, transport, say
        self._alg2 = spec.algorithm == 2
        self.sample_t: list[float] = []
        self.sample_x: list[np.ndarray] = []
        self.sample_v: list[np.ndarray] = []
        self.sample_theta_hat: list[np.ndarray] = []
        self.sample_p: list[np.ndarray] = []
        self.sample_q: list[np.ndarray] = []
        self.lateness = array("d")  # realtime, per step: seconds late against the jittered target
        self.start_error = array("d")  # realtime, per step: seconds late against the unjittered clock
        self.deadline_misses = 0
        self.updates_done = 0
        self.diverged_at = math.nan
        self.wall_start = math.nan
        self.wall_time_s = 0.0
        self.cpu_time_s = 0.0
        self.created = time.time()
        self.epoch_wall = math.nan
        # Agents lost while this one stepped: (id, step, wall time noticed, wall time last heard from).
        self.lost: list[tuple[int, int, float, float]] = []
        # Lost agents back (realtime): id, this agent's step when it saw the token again, wall time.
        self.rejoined: list[tuple[int, int, float]] = []
        self.resumed: list[tuple[int, float]] = []  # this agent's own rejoins: the first step it took, wall time
        self.write_error: str | None = None  # the last failed write of the agent's file, one line
        self.write_errors: list[dict[str, Any]] = []  # every kind of failed write (write_error_entry), with a count
        self._end_fd: int | None = None  # the reserved end record, open for writing in place
        self._flushed: dict[str, int] = {}  # series rows already in part files
        self._n_parts = 0
        self._flush_at = math.inf  # set when stepping starts (:meth:`start`)
        self.extra: dict[str, Any] = {}  # more keys of the whole file (a step profile: agents.node.stepprofile)
        self.watch = StepWatch(stepper, settings.sample_every)  # checked after every step (Node.step)

    def first_flush_s(self) -> float:
        """Seconds from the start of stepping to the first flush: between half and all of ``flush_s``, by agent.

        The agents of a run start stepping together; with one phase for all, every
        one of them would write its part file in the same step each second, a
        burst that makes a realtime step late on a machine with fewer cores than
        agents. Spread over the second half of the period, no flush is further
        apart than ``flush_s``.
        """
        ids = self._settings.all_ids
        return self._settings.flush_s * (0.5 + 0.5 * ids.index(self._spec.id) / len(ids))

    def start(self) -> None:
        """Stepping starts now: the origin of the file's wall-clock times, and the first flush's clock."""
        self.wall_start = time.time()
        self._flush_at = time.monotonic() + self.first_flush_s()

    def origin(self) -> float:
        """Wall-clock origin of the agent's times: when it started stepping (before that, when it was made)."""
        return self.wall_start if math.isfinite(self.wall_start) else self.created

    # ------------------------------------------------------------------ samples
    def sample(self) -> None:
        """Record the state now; a diverged state is recorded as NaN and raises :class:`Diverged`."""
        st = self._stepper
        if st.diverged():
            self.diverged_at = st.t
            nan = np.full(st.dim, np.nan)
            self._record(st.t, nan, nan, np.full(len(st.theta_hat), np.nan), nan, nan)
            raise Diverged(self._spec.id, st.k)
        p = st.p if st.p is not None else None
        self._record(st.t, st.x, st.v, st.theta_hat, p, st.q)

    def diverged_between_samples(self, k: int) -> None:
        """The state went non-finite since the last sample: its message would be dropped, and the neighbours hang.

        The engine finds it at the next sample (a non-finite state stays so), so that
        sample is the divergence time recorded; the agent stops now, at step k.
        """
        st, every, n = self._stepper, self._settings.sample_every, self._settings.n_steps
        t = min((k // every + 1) * every, n) * self._settings.dt
        self.diverged_at = t
        nan = np.full(st.dim, np.nan)
        self._record(t, nan, nan, np.full(len(st.theta_hat), np.nan), nan, nan)
        raise Diverged(self._spec.id, k)

    def _record(self, t: float, x: Any, v: Any, th: Any, p: Any, q: Any) -> None:
        self.sample_t.append(t)
        self.sample_x.append(np.array(x, dtype=float))
        self.sample_v.append(np.array(v, dtype=float))
        self.sample_theta_hat.append(np.array(th, dtype=float))
        if self._alg2:
            self.sample_p.append(np.array(p, dtype=float))
            self.sample_q.append(np.array(q, dtype=float))

    # ------------------------------------------------------------------ the file
    def arrays(self, status: str, detail: str, since: dict[str, int] | None = None) -> dict[str, Any]:
        """Everything the agent's file holds: its series from row ``since[key]`` on (default 0), and a snapshot.

        The series (:data:`agents.wire.agentfile.SERIES`) are the samples and the
        per-message and per-step logs; everything else (counters, link counts,
        status) is the state now. A part file holds the rows since the last flush.
        """
        c, st, spec, settings, rx = self._counters, self._stepper, self._spec, self._settings, self._receiver
        frm = since or {}
        p_dim, n_th = st.dim, len(st.theta_hat)

        def rows(seq: list[np.ndarray], key: str, width: int) -> np.ndarray:
            new = seq[frm.get(key, 0) :]
            return np.array(new, dtype=float).reshape(len(new), width)

        def log(buf: array, key: str) -> np.ndarray:
            return np.frombuffer(buf, dtype=float)[frm.get(key, 0) :].astype(np.float32)

        out: dict[str, Any] = {
            "id": np.int64(spec.id),
            "kind": np.str_(spec.kind),
            "algorithm": np.int64(spec.algorithm),
            "status": np.str_(status),
            "detail": np.str_(detail),
            "time_mode": np.str_(settings.time_mode),
            "steps_done": np.int64(st.k),
            "n_steps": np.int64(settings.n_steps),
            "diverged_at": np.float64(self.diverged_at),
            "wall_start": np.float64(self.wall_start),
            "wall_time_s": np.float64(self.wall_time_s if status != RUNNING else self._elapsed()),
            "cpu_time_s": np.float64(self.cpu_time_s),
            "max_rss_mb": np.float64(max_rss_mb()),
            "t": np.array(self.sample_t[frm.get("t", 0) :], dtype=float),
            "x": rows(self.sample_x, "x", p_dim),
            "v": rows(self.sample_v, "v", p_dim),
            "theta_hat": rows(self.sample_theta_hat, "theta_hat", n_th),
            "sent": np.int64(c.sent),
            "states_sent": np.int64(c.states_sent),  # the data states those carried (a lockstep batch: several)
            "batch": np.int64(settings.batch_of(spec.id) if settings.time_mode == "lockstep" else 1),
            "bytes_sent": np.int64(c.bytes_sent),
            "received": np.int64(c.received),
            "dropped": np.int64(c.dropped),
            "malformed": np.int64(c.malformed),
            "stale": np.int64(c.stale),
            "foreign": np.int64(c.foreign),
            "resent": np.int64(c.resent),
            "latency": log(c.latency, "latency"),
            "lateness": log(self.lateness, "lateness"),
            "ages": log(rx.ages, "ages"),
            "deadline_misses": np.int64(self.deadline_misses),
            "duplicate": np.int64(c.duplicate),
            "resend_copies": np.int64(c.resend_copies),
            "implausible": np.int64(c.implausible),
            "conflict": np.int64(c.conflict),
            "inconsistent": np.int64(c.inconsistent),
            # The first conflicts and statuses not honoured: sender, step, kind (agents.node.incoming.CONTENT,
            # SESSION, INCONSISTENT).
            "conflicts": np.array(c.conflicts, dtype=np.int64).reshape(-1, 3),
            "period": np.int64(spec.period),
            "offset": np.int64(spec.offset),
            "update_rate_hz": np.float64(self._update_rate(status)),
            "updates_done": np.int64(self.updates_done),  # its data messages: one published per update
            "start_error": log(self.start_error, "start_error"),
            "epoch_wall": np.float64(self.epoch_wall),
            # Agents lost while this one stepped: id, step, wall time noticed, wall time last heard from (NaN:
            # not a neighbour).
            "lost": np.array(self.lost, dtype=float).reshape(-1, 4),
            "rejoined": np.array(self.rejoined, dtype=float).reshape(-1, 3),  # id, step, wall time
            "resumed": np.array(self.resumed, dtype=float).reshape(-1, 2),  # its own first step back, wall time
        }
        src, dst = link_ends(rx.links)
        out["link_src"], out["link_dst"] = src, dst
        out.update(rx.counts.as_arrays("link_"))
        out["link_stale_log"] = rx.stale_log()
        # Intervals without a router, (n, 2), seconds since router_outages_origin (wall clock: when stepping
        # began); an end is NaN for one that lasted to the end. Peers have no router to lose.
        origin = self.origin()
        gaps = self._transport.link_outages() if settings.session_mode == "client" else []
        out["router_outages"] = np.array([(a - origin, b - origin) for a, b in gaps], dtype=float).reshape(-1, 2)
        out["router_outages_origin"] = np.float64(origin)
        if spec.algorithm == 2:
            out["p"] = rows(self.sample_p, "p", p_dim)
            out["q"] = rows(self.sample_q, "q", p_dim)
        # The engine's two per-step records (agents.node.stepwatch): the largest |theta_hat| over every step up
        # to the first state beyond the bound, and where that state's first such value is (-1s: none).
        watch = self.watch
        out["theta_hat_max"] = np.array(watch.theta_max, dtype=float)
        out["first_bad"] = np.array(watch.first_bad if watch.first_bad is not None else (-1, -1, -1), dtype=np.int64)
        if status != RUNNING:  # the log of the max's rises over the last steps: the whole file only (it is long)
            out["theta_hat_max_log"] = np.array(watch.log_rows(), dtype=float).reshape(-1, 1 + n_th)
            out.update(self.extra)
        return out

    def _update_rate(self, status: str) -> float:
        """Updates per second of stepping so far (a part's: until now); NaN only before the first step."""
        wall = self.wall_time_s if status != RUNNING else self._elapsed()
        return self.updates_done / wall if wall > 0 else math.nan

    def _elapsed(self) -> float:
        return time.time() - self.wall_start if math.isfinite(self.wall_start) else 0.0

    def maybe_flush(self) -> None:
        """Flush what was recorded since the last flush to a part file, once ``flush_s`` has passed."""
        if time.monotonic() < self._flush_at:
            return
        settings = self._settings
        self._flush_at = time.monotonic() + settings.flush_s
        if settings.out_dir is None:
            return
        part = self.arrays(RUNNING, "", self._flushed)
        try:
            write_part(part_path(settings.out_dir, self._spec.id, self._n_parts), part)
        except OSError as exc:
            if self.write_error is None:  # said once; the next flush tries again
                self._say(f"agent {self._spec.id}: {describe_write_error(exc)}")
            self.write_error = describe_write_error(exc)
            self._note_write_error(exc, "part file")
            return
        self._n_parts += 1
        for key in SERIES:
            if key in part:
                self._flushed[key] = self._flushed.get(key, 0) + len(part[key])

    def write(self, status: str, detail: str) -> Path | None:
        """Write the whole file (and remove the parts); None, with ``write_error`` set, if that fails."""
        out_dir = self._settings.out_dir
        if out_dir is None:
            return None
        try:
            path = write_whole(out_dir, self._spec.id, self.arrays(status, detail))
        except OSError as exc:
            self.write_error = describe_write_error(exc)
            self._note_write_error(exc, "agent file")
            self._write_end(status, detail)
            return None
        self._close_end()
        end_path(out_dir, self._spec.id).unlink(missing_ok=True)
        return path

    def _note_write_error(self, exc: OSError, what: str) -> None:
        entry = write_error_entry(exc, what)
        for e in self.write_errors:
            if (e["what"], e["errno"]) == (entry["what"], entry["errno"]):
                e["count"] += 1
                return
        self.write_errors.append({**entry, "count": 1})

    def reserve_end(self) -> None:
        """Write the end record's :data:`END_BYTES` now, while there is room, to fill in in place if need be."""
        out_dir = self._settings.out_dir
        if out_dir is None or self._end_fd is not None:
            return
        try:
            Path(out_dir).mkdir(parents=True, exist_ok=True)
            fd = os.open(end_path(out_dir, self._spec.id), os.O_WRONLY | os.O_CREAT, 0o600)
        except OSError as exc:
            self._note_write_error(exc, "end record")
            return
        try:
            os.pwrite(fd, b" " * END_BYTES, 0)
        except OSError as exc:
            self._note_write_error(exc, "end record")
        self._end_fd = fd

    def _write_end(self, status: str, detail: str) -> None:
        """Fill in the end record in place (no new space: its bytes were written by :meth:`reserve_end`)."""
        fd = self._end_fd
        if fd is None:
            return
        rec = {"status": status, "detail": detail[:1000], "steps_done": self._stepper.k, "write_errors": []}
        data = b""
        for e in self.write_errors:  # as many failed writes as fit
            rec["write_errors"].append(e)
            more = json.dumps(rec).encode()
            if len(more) > END_BYTES:
                rec["write_errors"].pop()
                break
            data = more
        data = data or json.dumps({**rec, "detail": detail[:200]}).encode()[:END_BYTES]
        try:
            os.pwrite(fd, data.ljust(END_BYTES), 0)
            os.fsync(fd)
        except OSError as exc:
            self._say(f"agent {self._spec.id}: cannot write its end record either: {exc.strerror or exc}")
        self._close_end()

    def _close_end(self) -> None:
        if self._end_fd is not None:
            os.close(self._end_fd)
            self._end_fd = None

    # ------------------------------------------------------------------ rejoining
    def resume(self) -> None:
        """Rejoin a realtime run under way: the epoch and last state from this agent's earlier file.

        The agent takes up its last flushed sample's state at the first step due
        after a short margin on the run's clock (the plant is where it was when
        last recorded: the time between is lost), keeps its earlier samples (its
        file then holds both lives, with the gap between) and starts publishing
        at once; its neighbours take it back when its token reappears.
        """
        settings, spec, out_dir = self._settings, self._spec, self._settings.out_dir
        assert out_dir is not None
        alg2 = spec.algorithm == 2
        f = load_agent_file(out_dir, spec.id)
        where = f"agent {spec.id}: --rejoin"
        if f is None or not len(f.get("t", ())):
            raise NodeError(f"{where}: no earlier file or sample of this agent in {out_dir}")
        epoch = float(f.get("epoch_wall", math.nan))
        if not math.isfinite(epoch):
            raise NodeError(f"{where}: its earlier file has no realtime epoch (was that run realtime?)")
        x, v, th = f["x"][-1], f["v"][-1], f["theta_hat"][-1]
        p, q = (f["p"][-1], f["q"][-1]) if alg2 and "p" in f else (None, None)
        if not all(np.isfinite(a).all() for a in (x, v, th) if a is not None):
            raise NodeError(f"{where}: its last sample is not finite (it diverged); nothing to resume from")
        tick = settings.dt / (1.0 + spec.clock_skew)
        k = max(int(f["steps_done"]), math.ceil((time.time() + settings.start_margin_s - epoch) / tick))
        if k >= settings.n_steps:
            raise NodeError(f"{where}: the run's clock is past its end (step {k} of {settings.n_steps})")
        self.epoch_wall = epoch
        self._stepper.restore(k, x, v, th, p, q)
        earlier_max, earlier_bad = stepped_fields(f, len(th), len(x), spec.algorithm)[:2]
        self.watch.resume(list(earlier_max) if earlier_max is not None else [abs(c) for c in th], earlier_bad)
        samples = ("t", "x", "v", "theta_hat", "p", "q") if alg2 and "p" in f else ("t", "x", "v", "theta_hat")
        self.sample_t.extend(float(t) for t in f["t"])
        lists = (self.sample_x, self.sample_v, self.sample_theta_hat, self.sample_p, self.sample_q)
        for lst, key in zip(lists, samples[1:], strict=False):
            lst.extend(np.asarray(f[key], dtype=float))
        self._flushed = {key: len(f[key]) for key in samples}  # the earlier life's samples are on disk already
        whole = agent_path(out_dir, spec.id)
        if whole.exists():  # it ended with a whole file: keep that as a part, or it would hide the new parts
            write_part(part_path(out_dir, spec.id, 0), {**f, "status": np.str_(RUNNING)})
            whole.unlink()
        self._n_parts = max((n for n, _ in parts_of(out_dir, spec.id)), default=-1) + 1
        earlier = np.asarray(f.get("resumed", np.zeros((0, 2))), dtype=float).reshape(-1, 2)
        self.resumed = [(int(a), float(b)) for a, b in earlier] + [(k, time.time())]
        # Its neighbours saw its token (declared before this) a little earlier, at a step of their own clocks.
        self._say(
            f"agent {spec.id}: rejoining: its first step back is {k} (t = {k * settings.dt:g} s, "
            f"{settings.start_margin_s:g} s ahead of the run's clock) from its sample at t = {float(f['t'][-1]):g} s"
        )
