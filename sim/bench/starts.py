"""``hetdat bench starts``: does a networked run come up every time? K consecutive short starts, each judged.

Each start is a short lockstep run of a scenario (default the paper's example,
``examples/paper-filter.toml``, with ``run.T`` cut to ``--T``), peer to peer by
default, through :func:`sim.net.launch.launch`; ``--workload pattern`` starts the
bare message-pattern processes of ``hetdat bench net`` instead
(:func:`sim.bench.net.pattern_rate`). A start *came up* when every agent passed
the start barrier (its file has a finite ``wall_start``; a pattern process, when
every process printed its rate). Reported per start: whether it came up, the
seconds from the launch to the last agent passing the barrier, the wall time, and
for a start that did not come up, which processes had not passed the barrier
after ``--hang-after`` seconds, each with where it was: a stack dump of its
threads (``py-spy dump --native`` if ``py-spy`` is on the PATH, and for a
process not merely waiting in the barrier also ``gdb``'s backtrace of every
thread; with neither tool, Python's ``faulthandler`` on SIGABRT, which ends the
process), written beside its log (``logs/<name>.stack.txt``) and summed up as
``hung`` or ``waiting in the barrier`` with the innermost Python frame of its
main thread and the zenoh frames it waits in. A start where no process hung but
some never saw the others (lost declarations) says so too.

A start that does not come up is retried once, in a fresh folder, and both
attempts are reported: ``failed_first`` counts the starts that failed their
first attempt (the failure rate), ``failed`` those that failed their retry too.
The exit code is 0 only when every start came up (at the first or the second
attempt).

The run folders stay in ``--out`` (default a temporary folder, removed unless
``--keep``; a failed start's folder is always kept and named in the report).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import shutil
import signal
import statistics
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents.node.startline import UP_LINE
from agents.wire.messages import FINISHED
from sim.bench.common import EXAMPLES, stderr_log

DEFAULT_SCENARIO = EXAMPLES / "paper-filter.toml"
_UP = UP_LINE  # the agents' start line (agents.node.startline), as the launcher reads it
_PY_FRAME = re.compile(r"^\s+(\S+) \((\S+\.py):(\d+)\)")  # py-spy: "    name (file.py:line)"
_FH_FRAME = re.compile(r'^\s+File "([^"]+\.py)", line (\d+) in (\S+)')  # faulthandler


@dataclass
class Attempt:
    """One attempt of one start.

    Attributes
    ----------
    came_up : bool
        Every process passed the start barrier.
    complete : bool
        The run finished every step.
    barrier_s : float
        Seconds from the launch to the last process passing the barrier (NaN if one never did).
    wall_s : float
        Seconds the attempt took in all.
    not_up : list of str
        Processes that had not passed the barrier ``hang_after`` seconds in.
    hung : list of str
        Those of them not even waiting in the barrier (stuck elsewhere: in zenoh).
    where : dict of str to str
        For each of them: the innermost Python frame of its main thread (or why none was taken).
    errors : dict of str to str
        Each failed process's own account (its file's detail, or the last line of its log).
    folder : str
        The attempt's run folder (kept when it failed).
    """

    came_up: bool
    complete: bool
    barrier_s: float
    wall_s: float
    not_up: list[str] = field(default_factory=list)
    hung: list[str] = field(default_factory=list)
    where: dict[str, str] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)
    folder: str = ""


# --------------------------------------------------------------------------- stack dumps
def dump_stacks(pid: int, out: Path, native: bool = False, allow_kill: bool = True) -> str:
    """Write a stack dump of every thread of process ``pid`` to ``out``; return which tool made it.

    ``py-spy dump --native`` (the Python threads, with the native frames between
    them) if ``py-spy`` is on the PATH; with ``native``, or without py-spy, also
    ``gdb -batch -ex "thread apply all bt"`` (every thread, zenoh's own included),
    appended. With neither, SIGABRT, which makes a process started with
    ``PYTHONFAULTHANDLER=1`` print its Python threads to its log and end (only
    when ``allow_kill``). Returns ``"none"`` when nothing could be taken.
    """
    tools: list[str] = []
    text = ""
    spy = shutil.which("py-spy")
    if spy is not None:
        for cmd in ([spy, "dump", "--native", "--pid", str(pid)], [spy, "dump", "--pid", str(pid)]):
            res = subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=False)
            if res.returncode == 0:  # native unwinding can fail where a plain Python dump works
                text += res.stdout
                tools.append("py-spy")
                break
    gdb = shutil.which("gdb")
    if gdb is not None and (native or not tools):
        res = subprocess.run(
            [gdb, "-p", str(pid), "-batch", "-ex", "thread apply all bt"],
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
        if "Thread " in res.stdout:
            text += "\n==== gdb: thread apply all bt\n" + res.stdout
            tools.append("gdb")
    if tools:
        out.write_text(text)
        return "+".join(tools)
    if allow_kill:
        try:
            os.kill(pid, signal.SIGABRT)
        except ProcessLookupError:
            return "none"
        return "faulthandler"
    return "none"


def _main_thread(text: str) -> list[str]:
    """The frames of the main thread in a py-spy dump, innermost first (none if it has no such thread)."""
    lines = text.splitlines()
    for n, line in enumerate(lines):
        if line.startswith("Thread ") and '"MainThread"' in line:
            out = []
            for frame in lines[n + 1 :]:
                if frame.startswith(("Thread ", "====")):
                    break
                out.append(frame)
            return out
    return []


def innermost_frame(text: str) -> str:
    """The innermost Python frame of the main thread in a py-spy or faulthandler dump ("" if none)."""
    for frame in _main_thread(text):
        m = _PY_FRAME.match(frame)
        if m:
            return f"{m.group(1)} ({Path(m.group(2)).name}:{m.group(3)})"
    # faulthandler prints 'Current thread 0x... (most recent call first):' then the frames.
    lines = text.splitlines()
    for n, line in enumerate(lines):
        if line.startswith(("Current thread", "Thread 0x")) and "most recent call first" in line:
            for frame in lines[n + 1 :]:
                m = _FH_FRAME.match(frame)
                if m:
                    return f"{m.group(3)} ({Path(m.group(1)).name}:{m.group(2)})"
                if not frame.strip():
                    break
    return ""


def rust_name(symbol: str) -> str:
    """The last two path segments of a Rust v0-mangled symbol (``Face::send_declare``), or the symbol itself."""
    parts: list[str] = []
    k = 0
    while k < len(symbol):
        m = re.compile(r"(\d+)_?").match(symbol, k)
        if m is None:
            k += 1
            continue
        n, k = int(m.group(1)), m.end()
        ident = symbol[k : k + n]
        if n and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", ident):
            parts.append(ident)
            k += n
    return "::".join(parts[-2:]) if parts else symbol


def _gdb_main_thread(text: str) -> list[str]:
    """The symbols of the main thread's frames in a gdb ``thread apply all bt`` (``Thread 1``), innermost first."""
    out: list[str] = []
    inside = False
    for line in text.splitlines():
        if line.startswith("Thread "):
            inside = line.startswith("Thread 1 ")
            continue
        if inside and line.startswith("#"):
            m = re.search(r" in (.+?) (?:\(|from )", line) or re.match(r"#\d+\s+(\S+)", line)
            if m:
                out.append(re.sub(r"\[[0-9a-f]{16}\]", "", m.group(1)))
    return out


def native_wait(text: str) -> str:
    """What the main thread waits on inside zenoh, from the native frames of a dump ("" if none).

    From a py-spy dump, the first two named native frames below the Python code, e.g.
    ``Mutex::lock_contended <- Primitives::send_declare`` (a declaration waiting for zenoh's
    routing lock); from a gdb one alone, the first two zenoh frames (``Session>::new``: in zenoh.open).
    """
    names = []
    for frame in _main_thread(text):
        if _PY_FRAME.match(frame):
            break
        sym = frame.strip().split(" (")[0]
        if sym.startswith("_R"):
            names.append(rust_name(sym))
    if not names:
        zenoh = [f for f in _gdb_main_thread(text) if "zenoh" in f]
        names = ["::".join(f.split("::")[-3:])[-80:] for f in zenoh]
    return " <- ".join(names[:2])


def waiting_in_barrier(text: str) -> bool:
    """Whether a dump's main thread is in the start barrier's wait (a process waiting for others, not hung).

    py-spy shows the Python frames (``Node._barrier``, the pattern's wait); gdb alone, only that the
    main thread waits in a subscriber's channel or sleeps, which is what the barriers do.
    """
    main = "\n".join(_main_thread(text))
    if main:
        return "Node._barrier" in main or ("_pattern (" in main and ("sleep" in main or "liveliness" in main.lower()))
    gdb = "\n".join(_gdb_main_thread(text))
    return ("flume" in gdb and "recv" in gdb) or "time_sleep" in gdb


# --------------------------------------------------------------------------- one start
class StartWatch:
    """Follows a start's processes by their logs; dumps the stacks of those not up after ``hang_after`` s.

    Parameters
    ----------
    up : re.Pattern
        What a process's log says once it has passed the start barrier.
    hang_after : float
    dump : bool
        Take the dumps (else only name the processes).
    """

    def __init__(self, up: re.Pattern[str], hang_after: float, dump: bool) -> None:
        self.up, self.hang_after, self.dump = up, hang_after, dump
        self.not_up: list[str] = []
        self.where: dict[str, str] = {}
        self.hung: list[str] = []
        self.up_at: dict[str, float] = {}  # when each process was first seen up, time.time()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def follow(self, children: Sequence[Any]) -> None:
        """Follow ``children`` (:class:`sim.net.processes.Child`) from a thread, from now on."""
        self._thread = threading.Thread(target=self._run, args=(list(children),), name="hetdat-bench-starts")
        self._thread.daemon = True
        self._thread.start()

    def follow_agents(self, handle: Any) -> None:
        """``launch``'s ``on_start``: follow the agents of ``handle`` (a :class:`sim.net.processes.RunHandle`)."""
        self.follow([c for c in handle.children if c.name.startswith("agent-")])

    def close(self) -> None:
        """Stop following (at the end of the attempt); waits for dumps under way."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=300)

    def _run(self, children: list[Any]) -> None:
        t0 = time.monotonic()
        pending = {c.name: c for c in children}
        while pending and not self._stop.wait(0.1):
            for name, c in list(pending.items()):
                try:
                    text = c.log.read_text(errors="replace")
                except OSError:
                    text = ""
                if self.up.search(text):
                    self.up_at[name] = time.time()
                if name in self.up_at or not c.alive:
                    del pending[name]
            if pending and time.monotonic() - t0 > self.hang_after:
                self.not_up = sorted(pending)
                if not self.dump:
                    self.where = dict.fromkeys(self.not_up, "not dumped")
                    return
                # Python stacks first, all at once (py-spy takes well under a second); then gdb for those
                # not merely waiting in the barrier, before the launcher ends them (timeout_s + 5 s).
                # A process that ended meanwhile is no longer dumped: its log says why.
                dumps = {
                    n: self._dump(pending[n], native=False)
                    if pending[n].alive
                    else ("none", f"exited ({pending[n].proc.returncode}) before its dump")
                    for n in self.not_up
                }
                texts = {n: text for n, (_, text) in dumps.items()}
                for n in self.not_up:
                    if dumps[n][0] != "none" and not waiting_in_barrier(texts[n]):
                        self.hung.append(n)
                        if dumps[n][0] == "py-spy" and shutil.which("gdb") is not None:
                            texts[n] = self._dump(pending[n], native=True)[1]
                for n in self.not_up:
                    self.where[n] = self._summary(pending[n], texts[n], n in self.hung)
                return

    def _dump(self, c: Any, native: bool) -> tuple[str, str]:
        """Dump ``c``'s stacks to ``<name>.stack.txt``: (the tool used, the dump's text or why there is none)."""
        out = c.log.with_name(f"{c.name}.stack.txt")
        try:
            tool = dump_stacks(c.proc.pid, out, native=native)
        except (OSError, subprocess.SubprocessError) as exc:
            return "none", f"no stack dump: {exc}"
        if tool == "faulthandler":
            try:
                c.proc.wait(timeout=5.0)  # it prints its threads and ends
            except subprocess.TimeoutExpired:
                pass
            log = c.log.read_text(errors="replace")
            out.write_text(log[log.find("Fatal Python error") :] if "Fatal Python error" in log else log)
        elif tool == "none":
            return tool, "no stack dump (no py-spy, no gdb)"
        return tool, out.read_text(errors="replace")

    def _summary(self, c: Any, text: str, hung: bool) -> str:
        if text.startswith(("no stack dump", "exited (")):
            return text
        frame = innermost_frame(text) or "no Python frame"
        wait = native_wait(text)
        state = "hung" if hung else "waiting in the barrier"
        return f"{state}: {frame}" + (f" <- {wait}" if wait and hung else "") + f" [{c.name}.stack.txt]"


def agents_attempt(
    scenario: Path, overrides: Sequence[str], topology: str, folder: Path, hang_after: float, dump: bool
) -> Attempt:
    """One short networked run of ``scenario``; judged by the agents' files and logs."""
    from sim.net.launch import launch

    watch = StartWatch(_UP, hang_after, dump)
    t0 = time.time()
    try:
        summ = launch(
            scenario,
            list(overrides),
            out=folder,
            topology=topology,
            record=False,
            figure=False,
            log=lambda m: None,
            on_start=watch.follow_agents,
        )
    finally:
        watch.close()
    wall = time.time() - t0
    starts, errors = {}, {}
    for f in sorted((folder / "agents").glob("agent-*.npz")):
        with np.load(f) as z:
            starts[f.stem] = float(z["wall_start"])
            if str(z["status"]) not in FINISHED:
                errors[f.stem] = str(z["detail"])
    ids = [int(i) for i in summ["processes"]]
    for i in ids:
        name = f"agent-{i}"
        if name not in starts:
            code = summ["processes"][str(i)].get("exit_code")
            errors[name] = f"no agent file (exit code {code}): " + _last_line(folder / "logs" / f"{name}.log")
    barrier = [starts.get(f"agent-{i}", math.nan) for i in ids]
    came_up = bool(barrier) and all(math.isfinite(b) for b in barrier)
    return Attempt(
        came_up=came_up,
        complete=bool(summ["complete"]),
        barrier_s=max(barrier) - t0 if came_up else math.nan,
        wall_s=wall,
        not_up=watch.not_up,
        hung=watch.hung,
        where=watch.where,
        errors=errors,
        folder=str(folder),
    )


def pattern_attempt(topology: str, folder: Path, steps: int, hang_after: float, dump: bool) -> Attempt:
    """One start of ``hetdat bench net``'s message pattern (6 processes on a ring), judged by its outcome."""
    from sim.bench.net import PATTERN_UP, StartFailed, pattern_rate

    folder.mkdir(parents=True, exist_ok=True)
    watch = StartWatch(re.compile(re.escape(PATTERN_UP.format(n=6))), hang_after, dump)
    t0 = time.time()
    err: dict[str, str] = {}
    came_up = complete = True
    try:
        pattern_rate(6, topology, steps, folder, barrier_s=max(10.0, hang_after + 5.0), on_start=watch.follow)
    except StartFailed as exc:
        came_up = complete = False
        err["pattern"] = str(exc)
    except RuntimeError as exc:
        complete = False
        err["pattern"] = str(exc)
    finally:
        watch.close()
    ups = [watch.up_at.get(f"p{i}", math.nan) for i in range(1, 7)]
    barrier = max(ups) - t0 if came_up and all(math.isfinite(u) for u in ups) else math.nan
    wall = time.time() - t0
    return Attempt(came_up, complete, barrier, wall, watch.not_up, watch.hung, watch.where, err, str(folder))


def _last_line(log: Path) -> str:
    try:
        lines = log.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return lines[-1] if lines else ""


# --------------------------------------------------------------------------- K starts
def bench_starts(
    runs: int = 50,
    topology: str = "peer",
    scenario: Path = DEFAULT_SCENARIO,
    T: float = 0.5,
    overrides: Sequence[str] = (),
    out: Path | None = None,
    keep: bool = False,
    hang_after: float = 8.0,
    dump: bool = True,
    retry: bool = True,
    workload: str = "agents",
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Start ``runs`` short networked runs one after the other; report each start and the totals.

    Parameters
    ----------
    runs : int
        Consecutive starts.
    topology : {"peer", "router"}
    scenario : Path
        Scenario file (``workload="agents"``).
    T : float
        ``run.T`` of each run, seconds (the pattern: T / dt steps of 1 ms).
    overrides : sequence of str
        More ``--set`` items.
    out : Path, optional
        Folder for the run folders (default: a temporary one).
    keep : bool
        Keep the folders of the starts that came up too.
    hang_after : float
        Seconds after which an agent not past the barrier is taken as hung and dumped
        (below the run's ``timeout_s``, 10 s by default, so it is dumped while it hangs).
    dump : bool
        Take stack dumps of hung agents.
    retry : bool
        Retry a start that did not come up, once.
    workload : {"agents", "pattern"}
    log : callable, optional
        A line per start (default: none).

    Returns
    -------
    dict
        ``starts`` (each with ``first`` and, when retried, ``retry``: :class:`Attempt`),
        ``came_up_first``, ``failed_first``, ``failed``, ``barrier_s`` (median, p90 and
        max over the first attempts that came up), ``wall_s``, ``zenoh`` and ``machine``.
    """
    say = log or (lambda m: None)
    if workload not in ("agents", "pattern"):
        raise ValueError(f"workload must be agents or pattern, got {workload!r}")
    sets = [f"run.T={T}", "run.tail_from=0", *overrides]
    tmp = None
    if out is None:
        tmp = tempfile.mkdtemp(prefix="hetdat-bench-starts-")
        out = Path(tmp)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    starts: list[dict[str, Any]] = []
    failed_folders: list[str] = []

    def attempt(n: int, tag: str) -> Attempt:
        folder = out / f"start-{n:03d}{tag}"
        if workload == "pattern":
            a = pattern_attempt(topology, folder, max(1, round(T * 1000)), hang_after, dump)
        else:
            a = agents_attempt(scenario, sets, topology, folder, hang_after, dump)
        if a.came_up and not keep:
            shutil.rmtree(folder, ignore_errors=True)
            a.folder = ""
        elif not a.came_up:
            failed_folders.append(str(folder))
        return a

    try:
        for n in range(1, runs + 1):
            first = attempt(n, "")
            rec: dict[str, Any] = {"start": n, "came_up": first.came_up, "first": asdict(first)}
            line = f"[{n}/{runs}] " + (
                f"up, barrier {first.barrier_s:.2f} s, {first.wall_s:.1f} s" if first.came_up else _failure(first)
            )
            if not first.came_up and retry:
                again = attempt(n, "-retry")
                rec["retry"] = asdict(again)
                rec["came_up"] = again.came_up
                line += "; retried: " + ("up" if again.came_up else _failure(again))
            starts.append(rec)
            say(line)
    finally:
        if tmp is not None and not failed_folders:
            shutil.rmtree(tmp, ignore_errors=True)
    firsts = [s["first"] for s in starts]
    barrier = sorted(a["barrier_s"] for a in firsts if a["came_up"] and math.isfinite(a["barrier_s"]))
    return {
        "workload": workload,
        "scenario": str(scenario) if workload == "agents" else "pattern: 6 processes on a ring",
        "topology": topology,
        "T": T,
        "runs": runs,
        "came_up_first": sum(a["came_up"] for a in firsts),
        "failed_first": sum(not a["came_up"] for a in firsts),
        "retried": sum("retry" in s for s in starts),
        "failed": sum(not s["came_up"] for s in starts),
        "barrier_s": _dist(barrier),
        "wall_s": time.perf_counter() - started,
        "failed_folders": failed_folders,
        "starts": starts,
        "zenoh": _zenoh_version(),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "load": os.getloadavg()},
    }


def _failure(a: Attempt) -> str:
    if a.hung:
        return "NOT up: " + ", ".join(f"{n} {a.where.get(n, '?')}" for n in a.hung)
    if a.not_up:
        return f"NOT up: {', '.join(a.not_up)} waiting in the barrier (none hung): " + next(
            iter(a.errors.values()), "no detail"
        )
    first = next(iter(a.errors.items()), ("?", "no detail"))
    return f"NOT up: {first[0]}: {first[1]}"


def _dist(xs: list[float]) -> dict[str, float | None]:
    if not xs:
        return {"median": None, "p90": None, "max": None}
    return {
        "median": statistics.median(xs),
        "p90": float(np.quantile(xs, 0.9)),
        "max": max(xs),
    }


def _zenoh_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("eclipse-zenoh")
    except PackageNotFoundError:
        return "unknown"


def starts_command(args: argparse.Namespace) -> int:
    """``hetdat bench starts``: :func:`bench_starts` from the command line; 0 if every start came up, else 1.

    Prints the report as JSON with ``--json``, else a few lines; a line per start goes to
    stderr while it runs (not with ``--json``).
    """
    from sim.scenario.fields import ScenarioError

    if args.runs < 1:
        raise ScenarioError(f"--runs: must be >= 1, got {args.runs}")
    if not args.T > 0:
        raise ScenarioError(f"--T: must be > 0, got {args.T}")
    scenario = Path(args.scenario) if args.scenario else DEFAULT_SCENARIO
    if not scenario.is_file():
        raise ScenarioError(f"--scenario: no such file {str(scenario)!r}")
    say = stderr_log(args.json)
    res = bench_starts(
        runs=args.runs,
        topology=args.topology,
        scenario=scenario,
        T=args.T,
        overrides=args.overrides,
        out=Path(args.out) if args.out else None,
        keep=args.keep,
        hang_after=args.hang_after,
        dump=not args.no_dump,
        retry=not args.no_retry,
        workload=args.workload,
        log=say,
    )
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        b = res["barrier_s"]
        what = f"{res['workload']}, {res['topology']}: {res['runs']} starts"
        print(f"  {what} in {res['wall_s']:.0f} s (zenoh {res['zenoh']})")
        print(f"  came up at the first attempt: {res['came_up_first']}; failed it: {res['failed_first']}")
        print(f"  retried: {res['retried']}; failed the retry too: {res['failed']}")
        if b["median"] is not None:
            print(f"  launch to barrier: median {b['median']:.2f} s, p90 {b['p90']:.2f} s, max {b['max']:.2f} s")
        for f in res["failed_folders"]:
            print(f"  failed start kept in {f}")
    return 0 if res["failed"] == 0 else 1
