"""``hetdat sweep`` and ``hetdat report``'s command lines.

Registered by :mod:`sim.cli`; light on purpose: building the parser imports no numpy, Zenoh or rerun.
"""

from __future__ import annotations

from sim.args import Subparsers, lazy, scenario_args


def register(sub: Subparsers) -> None:
    """Add this package's subcommands to ``sub``, in the order ``hetdat --help`` lists them."""
    _add_sweep(sub)
    _add_report(sub)


def _add_sweep(sub: Subparsers) -> None:
    """``hetdat sweep``, run by :func:`sim.study.sweep.sweep_command`."""
    p = sub.add_parser("sweep", help="run a grid of experiments in process (batched, parallel, resumable)")
    scenario_args(p)
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="a grid key (any --set key) and its values, e.g. --grid network.comm.loss.p=0,0.1,0.3 (repeatable; "
        "replaces the scenario's [sweep] grid key of that name); a value may be a TOML array: "
        "--grid 'network.links=[],[{from=3,to=4,channel=\"comm\",loss={p=0.8}}]'; new values or seeds on an "
        "existing --out add runs to it",
    )
    p.add_argument("--repeat", type=int, default=None, help="seeds per cell: run.seed + 0..K-1 (default 1)")
    p.add_argument("--jobs", type=int, default=None, help="processes for the batches (default: all cores)")
    p.add_argument("--batch-size", type=int, default=None, help="distinct runs per engine batch, at most; each "
                   "batch is written when it ends (default 4)")  # fmt: skip
    p.add_argument(
        "--networked",
        action="store_true",
        help="each cell as a multi-process run: lockstep, checked against its "
        "in-process twin; realtime (run.mode=realtime), measured and set beside its twin (OUT/twin) by hetdat report",
    )
    p.add_argument(
        "--cluster", default=None, metavar="ADDRESS", help="Dask scheduler to run the batches on (tcp://host:8786)"
    )
    p.add_argument("--out", default=None, help="sweep folder (default: out/<scenario name>-sweep)")
    p.add_argument("--force", action="store_true", help="start over a folder that holds another sweep")
    p.add_argument(
        "--converge",
        action="store_true",
        help="check every distinct run at dt/2 and dt/4 (not only the crossovers' runs and a sample); fills the "
        "converged column for every run",
    )
    p.add_argument(
        "--no-check",
        action="store_true",
        help="skip the step check (by default the runs each crossover is drawn from, and a seeded 10 %% sample of "
        "the rest, at most 8, are rerun at dt/2, and at dt/4 where they disagree); the report then says every "
        "finding is unchecked. HETDAT_STEP_CHECK=0 in the environment skips it too (not --converge). With "
        'run.dt = "auto" the check always runs: it chooses the step (sweep.json and check.json say how)',
    )
    p.set_defaults(func=lazy("sim.study.sweep", "sweep_command"))


def _add_report(sub: Subparsers) -> None:
    """``hetdat report``, run by :func:`sim.study.report.write.report_command`."""
    p = sub.add_parser("report", help="write report.md and its figures for one or more sweep folders")
    p.add_argument("dirs", nargs="+", metavar="DIR", help="sweep folder(s); the report goes into the first")
    p.add_argument("--out", default=None, help="folder for report.md and the figures (default: the first DIR)")
    p.set_defaults(func=lazy("sim.study.report.write", "report_command"))
