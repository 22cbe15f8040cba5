"""What a run will write on the disk, counted from the scenario; a run the output folder cannot hold is refused.

:func:`estimate` counts, as :mod:`sim.scenario.budget` counts memory, the bytes a run
writes at its peak (the formulas are in its docstring); :func:`check` compares them
with the free space of the output folder's disk (``shutil.disk_usage`` of its
nearest existing parent) and refuses, in one line naming the estimate, the free
space and the fixes, before anything is made. ``--force`` runs anyway: a disk that
fills then is the agents' ENOSPC, said as such in the summary.

The constants were measured on the paper's example (``examples/paper-filter.toml``,
T = 5 s, lockstep and realtime): the written bytes against this estimate are in
the notes of the change that made it.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

from sim.scenario.budget import human, n_samples
from sim.scenario.fields import ScenarioError
from sim.scenario.model import Scenario

# An .npz array's zip headers and .npy header; an agent's file holds about AGENT_ARRAYS of them.
NPZ_ENTRY_BYTES = 250
AGENT_ARRAYS = 64
LINK_BYTES = 2048  # an incoming link's counts and delay histogram in the agent's file
END_RECORD_BYTES = 4096  # agents.node.trajectory.END_BYTES, reserved while the agent runs
LOG_MARGIN_STEPS = 4096  # agents.node.stepwatch.LOG_MARGIN: the theta_hat max log's window beyond two samples
SUMMARY_BYTES, SUMMARY_AGENT_BYTES = 4096, 512
FIGURE_BYTES, FIGURE_POINT_BYTES = 256 * 1024, 32  # trajectories.png and .pdf: a fixed part and per plotted point
LINK_ROW_BYTES = 128  # a row of links.csv
SECRETS_BYTES, SECRETS_AGENT_BYTES = 2048, 3584  # the users file, the credentials and the ACL
LOG_BYTES = 1024  # a process's log of a run that goes well
# The live recording (rerun): a fixed part and each telemetry sample of an agent (measured, see the module docstring).
RECORDING_BYTES, RECORDING_SAMPLE_BYTES = 140 * 1024, 920
RECORD_MAX_MB = 1024.0  # the recorder's default budget (sim.record.live)
RECORD_RESERVE_BYTES = 256 << 20  # the free space the recorder keeps for the results (sim.record.live)


@dataclass(frozen=True)
class DiskEstimate:
    """The bytes a run writes, by part, and the peak (what must be free when it starts).

    Attributes
    ----------
    parts : dict of str to int
        ``"agent files"``, ``"agent part files"`` (alive until each agent's whole file
        is written), ``"outputs"``, ``"recording"``, ``"secrets and logs"``.
    peak : int
        The most on the disk at once.
    final : int
        What stays when the run has ended (the part files removed).
    """

    parts: dict[str, int]
    peak: int
    final: int


def estimate(
    scn: Scenario, mode: str = "run", figure: bool = True, record: bool = True, record_max_mb: float | None = None,
    free: int | None = None,
) -> DiskEstimate:  # fmt: skip
    """The bytes a run of ``scn`` writes.

    With ``S`` samples, ``n`` steps, ``N`` agents, ``P`` the position dimension,
    ``H_i`` agent i's ``theta_hat`` length, ``d_i`` its neighbours,
    ``F_i = 1 + 2P + H_i (+ 2P under Algorithm 2)`` its values per sample:

    - agent files (``mode="run"``), per agent: ``8 S F_i`` of samples, ``4 n d_i`` of
      message latencies (float32), in realtime ``4 n (2 + d_i)`` more (step lateness,
      start error, data ages), an Euler-Lagrange agent's ``theta_hat`` max log of
      at most ``8 (1 + H_i) min(n, 2 sample_every + 4096)``, ``2 KiB`` per incoming
      link and ``64 x 250`` bytes of headers;
    - agent part files: the samples and logs again (the whole file is written
      before the parts are removed), and the 4 KiB end record;
    - outputs: ``trajectory.npz`` ``8 S N (F + P) + 8 S (P + 1)``, ``summary.json``
      ``4 KiB + 512 N``, ``links.csv`` ``128`` a link, the figures ``256 KiB + 32 S N``;
    - recording: ``140 KiB + 920`` bytes per telemetry sample of an agent, within the
      recorder's budget (``record_max_mb``, default 1024 MB) and what it leaves of
      the free space (it stops at 256 MB left: none when less is free);
    - secrets and logs: ``2 KiB + 3.5 KiB N`` and ``1 KiB`` per process.

    The peak is the recording, secrets and logs, the agents' whole files and the
    larger of their part files and the outputs (written once the agents exited).
    ``mode="sim"``: the outputs only.
    """
    run = scn.run
    steps, S, N, P = run.n_steps, n_samples(run.n_steps, run.sample_every), len(scn.agents), scn.dim
    alg2 = scn.algorithm == 2
    F = max((2 * P + len(a.theta_hat0) for a in scn.agents), default=0) + (2 * P if alg2 else 0)
    links = sum(len(a.neighbours) for a in scn.agents)
    outputs = 8 * S * N * (F + P) + 8 * S * (P + 1) + SUMMARY_BYTES + SUMMARY_AGENT_BYTES * N
    outputs += LINK_ROW_BYTES * links + (FIGURE_BYTES + FIGURE_POINT_BYTES * S * N if figure else 0)
    if mode == "sim":
        return DiskEstimate({"outputs": outputs}, outputs, outputs)
    realtime = run.mode == "realtime"
    whole = series = 0
    for a in scn.agents:
        d, H = len(a.neighbours), len(a.theta_hat0)
        values = 8 * S * (1 + 2 * P + H + (2 * P if alg2 else 0)) + 4 * steps * d
        values += 4 * steps * (2 + d) if realtime else 0
        log = 8 * (1 + H) * min(steps, 2 * run.sample_every + LOG_MARGIN_STEPS) if a.kind == "euler-lagrange" else 0
        series += values
        whole += values + log + LINK_BYTES * d + AGENT_ARRAYS * NPZ_ENTRY_BYTES
    parts_bytes = series + N * END_RECORD_BYTES
    misc = SECRETS_BYTES + SECRETS_AGENT_BYTES * N + LOG_BYTES * (N + 2)
    rec = 0
    if record:
        telemetry = N * (steps // run.telemetry_every + 1)
        budget = int((RECORD_MAX_MB if record_max_mb is None else record_max_mb) * 1e6)
        rec = min(RECORDING_BYTES + RECORDING_SAMPLE_BYTES * telemetry, budget)
        if free is not None:
            rec = min(rec, max(0, free - RECORD_RESERVE_BYTES))
    parts = {"agent files": whole, "agent part files": parts_bytes, "outputs": outputs, "recording": rec,
             "secrets and logs": misc}  # fmt: skip
    peak = rec + misc + whole + max(parts_bytes, outputs)
    return DiskEstimate(parts, peak, rec + misc + whole + outputs)


def free_bytes(out: str | Path) -> tuple[int | None, Path]:
    """Free bytes on the disk of ``out`` (of its nearest existing parent), and that folder.

    None for a file system of no size (``/proc``, ``/sys``): it tells nothing of the space.
    """
    where = Path(out).absolute()
    while not where.exists() and where != where.parent:
        where = where.parent
    usage = shutil.disk_usage(where)
    return (usage.free if usage.total > 0 else None), where


def check(
    scn: Scenario, out: str | Path, mode: str = "run", figure: bool = True, record: bool = True,
    record_max_mb: float | None = None, force: bool = False,
) -> DiskEstimate | None:  # fmt: skip
    """Refuse a run whose peak bytes (:func:`estimate`) exceed the free space of ``out``'s disk.

    Returns the estimate of a run that may go ahead (None when the free space
    cannot be told, or ``force``).

    Raises
    ------
    ScenarioError
        One line: the estimate and its largest parts, the free space, the fixes.
    """
    if force:
        return None
    try:
        free, where = free_bytes(out)
    except OSError:
        free = None
    if free is None:
        return None  # the folder's own checks say what is wrong with it
    est = estimate(scn, mode, figure, record, record_max_mb, free)
    if est.peak <= free:
        return est
    shown = ", ".join(f"{k} {human(v)}" for k, v in est.parts.items() if v)
    if mode == "run":
        shown += "; the part files are gone before the outputs are written"
    fixes = "raise run.sample_dt, shorten run.T, give another --out"
    if mode == "run" and est.parts.get("recording"):
        fixes += ", a smaller --record-max-mb (or --no-record)"
    raise ScenarioError(
        f"out: the run will write about {human(est.peak)} at its peak ({shown}) but {where} has "
        f"{human(free)} free; {fixes}, or --force to run anyway"
    )
