"""A networked run's output folder: ``agents/``, ``logs/``, ``secrets/`` and the run manifest ``run.json``."""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from agents.atomic import write_atomic
from sim.net.options import RunOptions
from sim.results.paths import output_dir
from sim.scenario.model import Scenario

RUN_MANIFEST = "run.json"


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
    """

    out: Path
    agents: Path
    logs: Path

    @property
    def secrets(self) -> Path:
        """The run's credentials, users file and ACL (:func:`sim.net.credentials.write_secrets`)."""
        return self.out / "secrets"


def prepare_run_folder(opts: RunOptions, scn: Scenario, run_id: str) -> RunFolder:
    """Make the run's folders, remove an earlier run's agent files and write the manifest.

    The folder is ``opts.out``, or ``out/<name>-run``.
    """
    out_dir = output_dir(opts.out, scn.name, "-run")
    folder = RunFolder(out_dir, out_dir / "agents", out_dir / "logs")
    for d in (folder.agents, folder.logs):
        d.mkdir(parents=True, exist_ok=True)
    clear_agent_files(folder.agents)
    write_run_manifest(out_dir, opts.scenario, opts.overrides, run_id, opts.topology)
    return folder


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
