"""The ``[run]`` table: :class:`RunConfig` and its parser."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from agents.model.spec import TIME_MODES
from agents.node.settings import ON_AGENT_LOSS
from sim.scenario.fields import ScenarioError, as_choice, as_int, as_number, check_keys, whole_steps

AUTO_START = 1e-3
"""The first step ``run.dt = "auto"`` tries; each next one is half the one before."""

AUTO_LEVELS = 7
"""``run.dt = "auto"`` tries ``AUTO_START / 2**k`` for k = 0 .. ``AUTO_LEVELS - 1`` (down to 1.5625e-5 s)."""

AUTO_FINEST = AUTO_START / 2 ** (AUTO_LEVELS - 1)
"""The finest step ``run.dt = "auto"`` may choose: a duration that must be whole steps is validated against it."""


def step_of(k: int) -> float:
    """The k-th candidate step of ``run.dt = "auto"``, ``AUTO_START / 2**k``."""
    return AUTO_START / 2**k


AUTO_PLAN = (
    f'run.dt = "auto": hetdat sim runs {AUTO_START:g} s and {AUTO_START / 2:g} s and compares their tail metrics; '
    f"where they disagree (beyond run.converge_tolerance) or the coarser diverges, it goes on halving, each run "
    f"reused, down to {AUTO_FINEST:g} s against {AUTO_FINEST / 2:g} s, and keeps the largest step that agrees with "
    "its half (recorded in summary.json's dt_choice); when none does it stops with exit 1 and the table of every "
    f"step tried. Durations that must be whole steps are checked at {AUTO_FINEST:g} s; the time and memory "
    "budgets at the finest step the search may run"
)
"""What a ``run.dt = "auto"`` run will do, as ``hetdat check`` says it."""

_RUN_KEYS = (
    "T",
    "dt",
    "tail_from",
    "seed",
    "sample_dt",
    "mode",
    "timeout_s",
    "telemetry_every",
    "max_miss_fraction",
    "on_agent_loss",
    "converge",
    "converge_tolerance",
    "control_period_s",
    "check_seeds",
    "lookahead",
)


@dataclass(frozen=True)
class RunConfig:
    """The ``[run]`` table.

    Parameters
    ----------
    T : float
        Duration in seconds, > 0.
    dt : float
        Fixed step, > 0 and <= T. For ``run.dt = "auto"`` it is :data:`AUTO_FINEST` until the step
        is chosen (:mod:`sim.engine.autostep`): the finest step the search may choose, so that every
        duration that must be a whole number of steps (``period_s``, ``every_s``, ``control_period_s``)
        is one at every candidate that can hold it, and a default ``sample_dt`` never under-samples.
    tail_from : float
        Start of the window over which tail metrics are taken, in [0, T].
    seed : int
        Seeds every random choice of the run (random graphs, impairments).
    sample_dt : float
        Spacing of recorded samples; a whole multiple of dt (rounded to one).
    mode : {"lockstep", "realtime"}
        Time mode of a networked run; the in-process engine is always lockstep.
    timeout_s : float
        How long a networked agent waits for a neighbour before naming it and stopping.
    telemetry_every : int
        Steps between an agent's telemetry messages in a networked run.
    max_miss_fraction : float
        A realtime run whose agents miss more than this fraction of their step
        deadlines is marked ``degraded``.
    on_agent_loss : {"continue", "stop"}
        What a networked run does when an agent process dies (its liveliness
        token goes): its neighbours go on without it, or every agent stops at
        once with an error naming it.
    converge : bool or None
        ``hetdat sim`` checks its step (reruns at dt / 2, and dt / 4 where the first pair
        disagrees) unless this is false. None (the key absent) is the default check, which the
        test suite can turn off (``HETDAT_STEP_CHECK=0``); true asks for it explicitly (as
        ``--converge``: down to dt / 4 always); false skips it (as ``--no-check``).
    converge_tolerance : float
        Largest relative change of a tail metric between consecutive steps of a converged run.
    control_period_s : float or None
        Every agent's control period in seconds unless it gives its own ``period`` or
        ``period_s`` (a digital controller at ``1 / control_period_s`` Hz on a plant
        integrated at ``dt``); None: every step.
    dt_auto : bool
        ``run.dt = "auto"``: ``hetdat sim`` chooses the step (:mod:`sim.engine.autostep`).
    check_seeds : int
        Seeds (``seed`` .. ``seed + check_seeds - 1``, modulo 2^63) the step check runs at each step when the
        steps draw different realizations of the random impairments; >= 2 (an interval needs two).
    lookahead : bool
        Networked lockstep: a sender whose links all have a positive smallest delay sends
        several steps' states in one message (:mod:`agents.node.lockstep`); false: one per step.
        The result is the same either way.
    """

    T: float = 100.0
    dt: float = 1e-3
    tail_from: float = 60.0
    seed: int = 0
    sample_dt: float = 0.1
    mode: str = "lockstep"
    timeout_s: float = 10.0
    telemetry_every: int = 100
    max_miss_fraction: float = 0.01
    on_agent_loss: str = "continue"
    converge: bool | None = None
    converge_tolerance: float = 0.05
    control_period_s: float | None = None
    dt_auto: bool = False
    check_seeds: int = 5
    lookahead: bool = True

    @property
    def n_steps(self) -> int:
        """Number of Euler steps, ``round(T / dt)``."""
        return round(self.T / self.dt)

    @property
    def sample_every(self) -> int:
        """Steps between recorded samples (at least 1)."""
        return max(1, round(self.sample_dt / self.dt))


def require_step(run: RunConfig, command: str) -> None:
    """Refuse (ScenarioError) a ``run.dt = "auto"`` scenario for ``command``, which needs a step as a number.

    The choice is made in process (``hetdat sim``); a networked run must then be given the chosen
    step, so that it is the in-process run's twin and every agent process reads the same one.
    """
    if run.dt_auto:
        raise ScenarioError(
            f'run.dt: "auto" is chosen by hetdat sim, not by {command}: run `hetdat sim SCENARIO` first, read the '
            f"chosen step (summary.json, dt_choice.chosen), then `{command} SCENARIO --set run.dt=<that step>`"
        )


def parse_run(tab: Mapping[str, Any]) -> RunConfig:
    """The ``[run]`` table validated; a key not given takes :class:`RunConfig`'s default.

    Raises
    ------
    ScenarioError
    """
    check_keys(tab, _RUN_KEYS, "run")
    d = RunConfig()
    T = as_number(tab.get("T", d.T), "run.T")
    dt_auto = tab.get("dt") == "auto"
    # "auto": every duration is validated at the finest step the search may choose (see RunConfig.dt)
    dt = AUTO_FINEST if dt_auto else as_number(tab.get("dt", d.dt), "run.dt")
    if not T > 0:
        raise ScenarioError(f"run.T: must be > 0, got {T!r}")
    if not dt > 0:
        raise ScenarioError(f"run.dt: must be > 0, got {dt!r}")
    if dt > T:
        raise ScenarioError(f"run.dt: {dt!r} is longer than run.T = {T!r}")
    tail = as_number(tab.get("tail_from", min(d.tail_from, 0.6 * T)), "run.tail_from")
    if not 0 <= tail <= T:
        raise ScenarioError(f"run.tail_from: must lie in [0, T] = [0, {T!r}], got {tail!r}")
    seed = as_int(tab.get("seed", d.seed), "run.seed")
    if not 0 <= seed < 2**63:
        raise ScenarioError(f"run.seed: must lie in [0, 2^63), got {seed}")
    sample_dt = as_number(tab.get("sample_dt", max(d.sample_dt, dt) if T >= 1 else dt), "run.sample_dt")
    if not sample_dt >= dt:
        raise ScenarioError(f"run.sample_dt: must be >= run.dt = {dt!r}, got {sample_dt!r}")
    mode = as_choice(tab.get("mode", d.mode), "run.mode", TIME_MODES)
    timeout = as_number(tab.get("timeout_s", d.timeout_s), "run.timeout_s")
    if not timeout > 0:
        raise ScenarioError(f"run.timeout_s: must be > 0, got {timeout!r}")
    tel = as_int(tab.get("telemetry_every", d.telemetry_every), "run.telemetry_every")
    if tel < 1:
        raise ScenarioError(f"run.telemetry_every: must be >= 1 step, got {tel}")
    miss = as_number(tab.get("max_miss_fraction", d.max_miss_fraction), "run.max_miss_fraction")
    if not 0 <= miss <= 1:
        raise ScenarioError(f"run.max_miss_fraction: must lie in [0, 1], got {miss!r}")
    loss = as_choice(tab.get("on_agent_loss", d.on_agent_loss), "run.on_agent_loss", ON_AGENT_LOSS)
    converge = tab.get("converge", d.converge)
    if converge is not None and not isinstance(converge, bool):
        raise ScenarioError(f"run.converge: expected true or false, got {converge!r}")
    tol = as_number(tab.get("converge_tolerance", d.converge_tolerance), "run.converge_tolerance")
    if not 0 < tol < 1:
        raise ScenarioError(f"run.converge_tolerance: a relative change in (0, 1), e.g. 0.05, got {tol!r}")
    control = None
    if "control_period_s" in tab:
        control = float(whole_steps(tab["control_period_s"], dt, "run.control_period_s")) * dt
    seeds = as_int(tab.get("check_seeds", d.check_seeds), "run.check_seeds")
    if seeds < 2:
        raise ScenarioError(f"run.check_seeds: the seeds' interval needs at least 2 seeds, e.g. 5; got {seeds}")
    ahead = tab.get("lookahead", d.lookahead)
    if not isinstance(ahead, bool):
        raise ScenarioError(f"run.lookahead: expected true or false, got {ahead!r}")
    return RunConfig(
        T, dt, tail, seed, sample_dt, mode, timeout, tel, miss, loss, converge, tol, control, dt_auto, seeds, ahead
    )
