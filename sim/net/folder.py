"""A networked run's output folder: ``agents/``, ``logs/``, ``secrets/`` and the run manifest ``run.json``.

Who may read it: the results follow the user's umask, as ``hetdat sim``'s do,
but a secure run's folder is made 0700 (:data:`PRIVATE_MODE`): its recording and
logs hold the run's telemetry, and ``secrets/`` its credentials. ``hetdat run
--share`` leaves it to the umask. ``secrets/`` (0700, files 0600), ``run.json``
and the agents' own files (0600, :func:`agents.wire.atomic.write_atomic`'s private
default) are private in every run.

The folder is made before the router starts (its log goes in ``logs/``), but an
earlier run's agent files are removed and ``run.json`` written only once the run
has its router (:func:`begin_run`): a run refused at its start (a taken port)
removes what it made (:meth:`RunFolder.discard`) and leaves an earlier run's
files as they were.
"""

from __future__ import annotations

import json
import os
import shutil
import stat
import time
from collections.abc import Sequence
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path

from agents.wire.atomic import write_atomic
from sim.net.options import RunOptions
from sim.results.paths import OutputError, default_out, output_dir
from sim.scenario.model import Scenario

RUN_MANIFEST = "run.json"
PRIVATE_MODE = 0o700  # a secure run's folder, unless --share


@dataclass(frozen=True)
class RunFolder:
    """Where one run writes: the output folder and its parts.

    Attributes
    ----------
    out : Path
        ``summary.json``, ``trajectory.npz``, the figure, the recording and :data:`RUN_MANIFEST`.
    agents : Path
        The agents' own files (``agent-<id>.npz`` and their parts).
    logs : Path
        One log per child process (``<name>.log``); a failed peer start's logs under ``start-<n>/``.
    made : tuple of Path
        The folders (among ``out``, ``agents``, ``logs``, ``secrets``) this run created, outermost first.
    mode_before : int or None
        ``out``'s mode before this run made it private (None: unchanged, or made by this run).
    """

    out: Path
    agents: Path
    logs: Path
    made: tuple[Path, ...] = field(default=(), compare=False)
    mode_before: int | None = field(default=None, compare=False)

    @property
    def secrets(self) -> Path:
        """The run's credentials, users file and ACL (:func:`sim.net.credentials.write_secrets`)."""
        return self.out / "secrets"

    def discard(self) -> None:
        """Remove what a run refused at its start made: the router's log, and the folders it created.

        A folder that existed before keeps whatever else it holds (an earlier
        run's results); ``out`` gets its earlier mode back.
        """
        with suppress(OSError):
            (self.logs / "router.log").unlink()
        if self.secrets in self.made:
            shutil.rmtree(self.secrets, ignore_errors=True)
        for d in reversed(self.made):
            with suppress(OSError):  # not empty: something else is in it, and stays
                d.rmdir()
        if self.mode_before is not None:
            with suppress(OSError):
                os.chmod(self.out, self.mode_before)


def prepare_run_folder(opts: RunOptions, scn: Scenario, run_id: str) -> RunFolder:
    """Make the run's folders, private (0700) for a secure run unless ``opts.share``.

    The folder is ``opts.out``, or ``out/<name>-run``. Nothing in it is removed
    or replaced yet (:func:`begin_run` does that once the run has its router).
    ``run_id`` is the run's key prefix (unused here; :func:`begin_run` writes it).

    Raises
    ------
    OutputError
        If the folder cannot be made or written, or made private (not the user's own).
    """
    del run_id  # begin_run writes it, once the run has its router
    target = Path(opts.out) if opts.out is not None else default_out(scn.name, "-run")
    parts = (target, target / "agents", target / "logs", target / "secrets")
    existed = {p for p in parts if p.exists()}
    out_dir = output_dir(opts.out, scn.name, "-run")
    before = stat.S_IMODE(out_dir.stat().st_mode)
    for d in (out_dir / "agents", out_dir / "logs"):
        d.mkdir(parents=True, exist_ok=True)
    private = opts.authenticated and not opts.share
    if private:
        try:
            os.chmod(out_dir, PRIVATE_MODE)
        except OSError as exc:
            raise OutputError(
                f"--out {str(out_dir)!r}: cannot make the folder private (mode 700: {exc.strerror or exc}); "
                "give --out a folder of your own, or --share to leave its mode as it is"
            ) from None
    changed = private and target in existed and before != PRIVATE_MODE
    made = tuple(p for p in parts if p not in existed)
    return RunFolder(out_dir, out_dir / "agents", out_dir / "logs", made, before if changed else None)


def begin_run(folder: RunFolder, opts: RunOptions, run_id: str) -> None:
    """The run has its router (or is peer to peer): remove an earlier run's agent files and write the manifest."""
    clear_agent_files(folder.agents)
    write_run_manifest(folder.out, opts.scenario, opts.overrides, run_id, opts.topology)


def clear_agent_files(agent_dir: Path) -> None:
    """Remove the agent files (whole and parts) of an earlier run or start in ``agent_dir``."""
    for f in [*agent_dir.glob("agent-*.npz"), *agent_dir.glob("agent-*.part-*")]:
        f.unlink()


def write_run_manifest(
    out_dir: Path, scenario: str | Path, overrides: Sequence[str], run_id: str, topology: str
) -> None:
    """Write ``run.json``: what ``hetdat assemble`` needs to rebuild the outputs if the launcher dies."""
    body = {
        "scenario": str(Path(scenario).resolve()),
        "overrides": list(overrides),
        "run_id": run_id,
        "topology": topology,
        "started": time.time(),
    }
    write_atomic(out_dir / RUN_MANIFEST, json.dumps(body, indent=2) + "\n")
