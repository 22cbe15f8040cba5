"""The Python API: what ``hetdat check``, ``sim``, ``sweep``, ``run`` and ``report`` do, called from Python.

Each function runs the code its command runs (no second implementation): :func:`simulate` is
:func:`sim.engine.command.simulate_scenario`, :func:`sweep` is :func:`sim.study.sweep.sweep_command`
given the arguments ``hetdat sweep`` would parse, :func:`run` is
:func:`sim.net.commands.launch_stoppable`, :func:`report` is :func:`sim.study.report.write.write_report`,
:func:`check` is :func:`sim.scenario.check.resolved`. So a result here is the command's result:
the same ``summary.json``, the same rows, the same ``report.json``. The defaults are the commands'
defaults (a figure is drawn, a networked run is recorded) unless a keyword says otherwise.

Bad input raises :class:`ScenarioError`, one line naming the field and the fix (the CLI's exit 2).
A run that diverged or is NOT converged is no exception: it is a result that says so first
(:attr:`Result.verdict`, its ``repr``, its ``summary``), as ``hetdat sim`` says it and exits 1.

Imported by ``sim``'s lazy re-exports (``import sim; sim.simulate(...)``); this module imports the
engine only when a run starts.
"""

from __future__ import annotations

import json
import weakref
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sim.scenario import model
from sim.scenario.fields import ScenarioError
from sim.scenario.model import Scenario

if TYPE_CHECKING:
    from numpy.typing import NDArray

    from sim.engine.command import SimRun

__all__ = ["Result", "Rows", "Scenario", "ScenarioError", "check", "load", "report", "run", "simulate", "sweep"]

# The file and --set items each scenario load() returned was read from: a run that reloads the file (the
# step check over seeds, dt = "auto", a sweep, the agents of a networked run) reloads exactly that.
_SOURCES: dict[int, tuple[Path, tuple[str, ...]]] = {}


def load(path: str | Path, set: Mapping[str, object] | None = None) -> Scenario:
    """Read, override and validate a scenario file, as every command does.

    Parameters
    ----------
    path : str or Path
        The TOML scenario file.
    set : mapping, optional
        Overrides, each as ``--set KEY=VALUE``: a dotted key (``"run.dt"``, ``"agents.5.beta"``,
        ``"network.comm.loss.p"``) and a Python value (a number, a string, a bool, a list, a dict),
        written as the TOML value the command line would parse.

    Returns
    -------
    Scenario
        The validated, resolved scenario (frozen). Change it by loading again with other ``set``
        items: the runs below reload its file with its items, and refuse a scenario this function
        did not return.

    Raises
    ------
    ScenarioError
        A file that cannot be read or is not valid, an override that names no field, a value out of range.
    """
    items = tuple(_set_item(k, v) for k, v in (set or {}).items())
    scn = model.load(path, list(items))
    key = id(scn)
    _SOURCES[key] = (Path(path), items)
    weakref.finalize(scn, _SOURCES.pop, key, None)  # the id is free again once the scenario is gone
    return scn


def check(scenario: Scenario) -> list[str]:
    """The warnings and the accuracy notes ``hetdat check`` prints for ``scenario``, in its order.

    The warnings are what the scenario breaks (a theorem's condition, an assumption, a setting with
    no effect); the accuracy notes are loops the step does not resolve. Nothing is run.
    """
    from sim.scenario.check import resolved

    doc = resolved(scenario)
    return [*doc["warnings"], *doc["accuracy"]]


class Result:
    """One in-process run, as ``hetdat sim`` made it: its arrays, its ``summary.json`` and its verdict.

    Said first, as the command says it: :attr:`verdict` is ``"diverged"``, ``"not converged"``,
    ``"interrupted"``, ``"no step passed"`` (``run.dt = "auto"`` found none: there is no result),
    ``"check interrupted"``, ``"not checked"`` or ``"converged"``; ``repr`` opens with the lines
    ``hetdat sim`` prints first. :attr:`exit_code` is the command's (0 only for a converged or
    unchecked complete run). Only the arrays are missing when there is no result.

    Attributes
    ----------
    scenario : Scenario
        The run's scenario (with ``run.dt = "auto"``, the chosen step's).
    summary : dict or None
        ``summary.json``'s content (its ``divergence`` and ``convergence`` blocks say what went wrong);
        None when there is no result.
    metrics : dict
        ``summary["metrics"]``: the tail's tracking, mean and consensus errors, the settling time, ``diverged``.
    out : Path or None
        The folder written (``summary.json``, ``trajectory.npz``, the figure); None when none was asked.
    exit_code : int
        ``hetdat sim``'s exit code for this run: 0, 1 (diverged, NOT converged, no step passed) or 130.
    dt_choice : dict or None
        The ``run.dt = "auto"`` search's record.
    t, x, v, theta_hat, p, q, r, r_avg : ndarray
        The samples (:class:`sim.engine.batch.Result`): times ``(S,)``; positions, velocities and references
        ``(S, N, p)``, agents in file order; Algorithm 2's filter states (None for Algorithm 1); the average
        reference ``(S, p)``. A diverged run's samples after its divergence are NaN.
    """

    def __init__(self, ran: SimRun) -> None:
        self._ran = ran

    @property
    def scenario(self) -> Scenario:  # noqa: D102 - in the class's Attributes
        return self._ran.scenario

    @property
    def summary(self) -> dict[str, Any] | None:  # noqa: D102
        return self._ran.summary

    @property
    def metrics(self) -> dict[str, Any]:  # noqa: D102
        return {} if self._ran.summary is None else self._ran.summary["metrics"]

    @property
    def out(self) -> Path | None:  # noqa: D102
        return self._ran.out

    @property
    def exit_code(self) -> int:  # noqa: D102
        return self._ran.code

    @property
    def dt_choice(self) -> dict[str, Any] | None:  # noqa: D102
        return self._ran.dt_choice

    @property
    def diverged(self) -> bool:
        """Whether the run diverged (its ``summary["divergence"]`` says where and why)."""
        return bool(self.metrics.get("diverged"))

    @property
    def converged(self) -> bool | None:
        """The step check's verdict: True, False (NOT converged), None (not checked, or no check to make)."""
        conv = (self._ran.summary or {}).get("convergence") or {}
        return conv.get("converged") if conv.get("checked", True) else None

    @property
    def verdict(self) -> str:
        """What this run is worth, in a few words, the worst first (see the class)."""
        summ = self._ran.summary
        if summ is None:
            return "no step passed"
        if not summ["complete"]:
            return "interrupted"
        if self.diverged:
            return "diverged"
        conv = summ.get("convergence") or {}
        if conv.get("interrupted"):
            return "check interrupted"
        if conv.get("checked") is False or not conv:
            return "not checked"
        return "converged" if conv.get("converged") else "not converged"

    def lines(self) -> list[str]:
        """The lines ``hetdat sim`` prints first: the divergence, then the step check's verdict."""
        from sim.engine.autostep import RULE
        from sim.results.summary import divergence_line, step_lines

        summ = self._ran.summary
        if summ is None:
            return [f'run.dt = "auto": NO step passed ({RULE}); there is no result (dt_choice says each step tried)']
        first = divergence_line(summ)
        return ([first] if first else []) + step_lines(summ)

    def __repr__(self) -> str:
        head = "; ".join(self.lines()) or self.verdict
        dt = f", dt = {self.scenario.run.dt:g} s" if not self.scenario.run.dt_auto else ""
        return f"<Result {self.scenario.name!r}{dt}: {self.verdict}: {head}>"

    def _samples(self, name: str) -> Any:
        res = self._ran.result
        if res is None:
            raise ValueError(f'{name}: there is no result (run.dt = "auto": no step passed; see dt_choice)')
        return getattr(res, name)

    @property
    def t(self) -> NDArray:  # noqa: D102
        return self._samples("t")

    @property
    def x(self) -> NDArray:  # noqa: D102
        return self._samples("x")

    @property
    def v(self) -> NDArray:  # noqa: D102
        return self._samples("v")

    @property
    def theta_hat(self) -> NDArray:  # noqa: D102
        return self._samples("theta_hat")

    @property
    def p(self) -> NDArray | None:  # noqa: D102
        return self._samples("p")

    @property
    def q(self) -> NDArray | None:  # noqa: D102
        return self._samples("q")

    @property
    def r(self) -> NDArray:  # noqa: D102
        return self._samples("r")

    @property
    def r_avg(self) -> NDArray:  # noqa: D102
        return self._samples("r_avg")


def simulate(
    scenario: Scenario,
    *,
    converge: bool = True,
    out: str | Path | None = None,
    figure: bool = True,
    force: bool = False,
) -> Result:
    """Simulate ``scenario`` in process, as ``hetdat sim`` does; the step checked when ``converge``.

    Parameters
    ----------
    scenario : Scenario
        From :func:`load`.
    converge : bool
        Check the step as ``hetdat sim`` does (:func:`sim.engine.command.check_plan`): a rerun at dt / 2,
        and at dt / 4 where they disagree; the full check with ``run.converge = true``; skipped when the
        file says ``run.converge = false`` or the environment ``HETDAT_STEP_CHECK=0``, and said so.
        False is ``--no-check``. ``run.dt = "auto"`` chooses the step as ``hetdat sim`` does (the choice
        is the check).
    out : str or Path, optional
        Write ``summary.json``, ``trajectory.npz`` (and the figure) there, as ``hetdat sim --out``; None
        writes nothing.
    figure : bool
        Draw ``trajectories.png`` and ``.pdf`` in ``out`` (``--no-figure`` when False).
    force : bool
        ``--force``: run a team the memory and time budgets would refuse.

    Returns
    -------
    Result
        A diverged run, or one whose step check says NOT converged, returns normally: its
        :attr:`Result.verdict` says so (``"diverged"``, ``"not converged"``), its ``repr`` opens with
        it, its ``summary`` holds the ``divergence`` and ``convergence`` blocks, and its ``exit_code``
        is 1, as ``hetdat sim`` exits 1. Check the verdict before using a number.

    Raises
    ------
    ScenarioError
        Bad input: a scenario :func:`load` did not return, a run over the budgets, an ``out`` that
        cannot be written.
    """
    from sim.engine.command import check_plan, simulate_scenario

    path, items = _source(scenario)
    plan, why = check_plan(scenario, no_check=not converge, no_check_why="converge=False was given")
    ran = simulate_scenario(
        scenario,
        lambda extra: model.load(path, [*items, *extra]),
        out,
        write=out is not None,
        figure=figure,
        converge=plan,
        skip_why=why,
        force=force,
        auto_unskipped=not converge or scenario.run.converge is False,
    )
    return Result(ran)


class Rows(list[dict[str, Any]]):
    """A sweep's rows (``results.json``, one per run, sorted as the command writes them), and its verdict.

    Attributes
    ----------
    out : Path
        The sweep folder (``results.csv``, ``cells.csv``, ``check.json``: the step check of the findings).
    exit_code : int
        ``hetdat sweep``'s exit code: 0; 1 when a crossover's runs are NOT converged in the step or a
        networked run differs from its in-process twin (stderr said which); 128 + the signal when stopped.
    """

    def __init__(self, rows: Sequence[dict[str, Any]], out: Path, exit_code: int) -> None:
        super().__init__(rows)
        self.out = out
        self.exit_code = exit_code

    @property
    def ok(self) -> bool:
        """Whether the sweep is complete and its findings hold at a finer step (exit code 0)."""
        return self.exit_code == 0


def sweep(
    scenario: Scenario,
    grid: Mapping[str, Sequence[object]],
    *,
    out: str | Path,
    repeat: int | None = None,
    converge: bool = True,
    jobs: int | None = None,
    force: bool = False,
) -> Rows:
    """Run a grid of experiments in process, as ``hetdat sweep`` does; the rows of its ``results.json``.

    Parameters
    ----------
    scenario : Scenario
        From :func:`load`; its file's ``[sweep]`` table holds the keys ``grid`` does not give.
    grid : mapping
        Each key a ``--set`` key, with its values (``{"network.comm.loss.p": [0.0, 0.2]}``), as
        ``--grid KEY=V1,V2``.
    out : str or Path
        The sweep folder; one that holds this sweep's runs resumes it (the runs there are kept).
    repeat : int, optional
        Seeds per cell (``--repeat``; default the ``[sweep]`` table's, else 1).
    converge : bool
        The sweep's step check of its findings (False is ``--no-check``).
    jobs : int, optional
        Processes for the batches (default: all cores).
    force : bool
        Start over a folder that holds another sweep.

    Returns
    -------
    Rows
        A list of the runs' rows, with ``out`` and the command's ``exit_code``: not 0 when a finding is
        NOT converged in the step (``check.json``; the rows' ``converged`` column) or the sweep was stopped.

    Raises
    ------
    ScenarioError
        Bad input (a grid key that names no field, a value out of range, a folder of another sweep).
    """
    from sim.cli import build_parser
    from sim.study.grid import toml_value
    from sim.study.store import read_results
    from sim.study.sweep import sweep_command

    path, items = _source(scenario)
    argv = ["sweep", str(path), "--out", str(out)]
    for item in items:
        argv += ["--set", item]
    for key, values in grid.items():
        if isinstance(values, str | bytes) or not isinstance(values, Sequence):
            raise ScenarioError(f"grid[{key!r}]: expected a list of values, e.g. {{{key!r}: [0.0, 0.2]}}")
        argv += ["--grid", f"{key}=" + ",".join(toml_value(_plain(v)) for v in values)]
    if repeat is not None:
        argv += ["--repeat", str(repeat)]
    if jobs is not None:
        argv += ["--jobs", str(jobs)]
    if not converge:
        argv.append("--no-check")
    if force:
        argv.append("--force")
    code = sweep_command(build_parser().parse_args(argv))
    return Rows(read_results(out), Path(out), code)


def run(
    scenario: Scenario,
    *,
    out: str | Path,
    topology: str = "router",
    record: bool = True,
    force: bool = False,
    **options: Any,
) -> dict[str, Any]:
    """Run ``scenario`` as one OS process per agent over Zenoh, as ``hetdat run`` does; its summary.

    Parameters
    ----------
    scenario : Scenario
        From :func:`load`; every agent reads its file with its ``set`` items.
    out : str or Path
        The run's folder (``summary.json``, ``trajectory.npz``, the agents' files, the recording).
    topology : {"router", "peer"}
    record : bool
        Start the rerun recorder (``--no-record`` when False).
    force : bool
        ``--force``: a realtime run this machine's measured capacity does not admit runs anyway, as do
        the memory and time budgets' refusals.
    **options
        The other keywords of :func:`sim.net.launch.launch` (``secure``, ``tls``, ``run_id``,
        ``router_listen``, ``record_max_mb``, ``share``, ``figure``, ``progress``, ``log``).

    Returns
    -------
    dict
        ``summary.json``'s content. ``hetdat run`` exits 1 when it is not ``complete`` or is
        ``degraded`` (its ``warnings`` and ``faults`` say why): check both before using a number.
        SIGINT or SIGTERM stops the run; what ran is written and the summary is not complete.

    Raises
    ------
    ScenarioError
        Bad input, or a realtime run refused by admission (the message says how to admit it).
    """
    from sim.net.commands import launch_stoppable

    path, items = _source(scenario)
    summ, _stopped = launch_stoppable(path, items, out=out, topology=topology, record=record, force=force, **options)
    return summ


def report(folders: str | Path | Sequence[str | Path], out: str | Path | None = None) -> dict[str, Any]:
    """Write ``report.md``, ``report.json`` and the figures of sweep folders, as ``hetdat report``; ``report.json``.

    Parameters
    ----------
    folders : str, Path or sequence of them
        Sweep folders (those of the first one's scenario are merged).
    out : str or Path, optional
        Where the report goes (default: the first folder).

    Returns
    -------
    dict
        ``report.json``'s content (each finding, its step check and what broke it, said first).
    """
    from sim.study.report.write import write_report

    dirs = [folders] if isinstance(folders, str | Path) else list(folders)
    path = write_report(dirs, out)
    return json.loads((path.parent / "report.json").read_text())


def _source(scn: Scenario) -> tuple[Path, tuple[str, ...]]:
    """The file and ``--set`` items ``scn`` was loaded from; ScenarioError when :func:`load` did not return it."""
    if not isinstance(scn, Scenario):
        raise ScenarioError(f"scenario: expected a Scenario from sim.load(path), got {type(scn).__name__}")
    src = _SOURCES.get(id(scn))
    if src is None:
        raise ScenarioError(
            "scenario: not one sim.load returned (a changed copy cannot be rerun from its file); "
            "load it with the change: sim.load(path, set={...})"
        )
    return src


def _plain(v: object) -> object:
    """A numpy scalar as the Python number it holds (the TOML writer takes Python values)."""
    item = getattr(v, "item", None)
    return item() if callable(item) and not isinstance(v, list | tuple | dict | str) else v


def _set_item(key: object, value: object) -> str:
    """One ``set`` entry as the ``--set KEY=VALUE`` item the command line would be given."""
    from sim.study.grid import toml_value

    if not isinstance(key, str) or not key:
        raise ScenarioError(f"set: keys are dotted scenario keys such as 'run.dt', got {key!r}")
    try:
        return f"{key}={toml_value(_plain(value))}"
    except ScenarioError:
        raise ScenarioError(
            f"set[{key!r}]: {value!r} ({type(value).__name__}) is not a scenario value; "
            "give a number, a string, a bool, a list or a dict"
        ) from None
