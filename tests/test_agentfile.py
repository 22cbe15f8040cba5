"""An agent's file as it goes: part files flushed while it runs, readable when it never wrote its whole file."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from agents.node.process import Node
from agents.wire.agentfile import (
    LOST,
    agent_ids,
    join_parts,
    load_agent_file,
    pack,
    part_path,
    parts_of,
    unpack,
    write_npz,
    write_part,
    write_whole,
)
from sim.net.assemble import assemble
from sim.net.cmdline import node_settings
from sim.results.summary import summary
from sim.scenario.model import load
from tests.equivalence import run_memory_nodes

ROOT = Path(__file__).resolve().parent.parent
FILTER = ROOT / "examples" / "paper-filter.toml"
SETS = ["run.T=0.6", "run.tail_from=0.2", "run.sample_dt=0.01"]


def test_parts_join_series_and_keep_the_last_snapshot(tmp_path: Path) -> None:
    a = {"t": np.array([0.0, 0.1]), "x": np.ones((2, 2)), "sent": np.int64(3), "status": np.str_("running")}
    b = {"t": np.array([0.2]), "x": np.zeros((1, 2)), "sent": np.int64(7), "status": np.str_("running")}
    joined = join_parts([a, b])
    assert joined is not None
    assert joined["t"].tolist() == [0.0, 0.1, 0.2] and joined["x"].shape == (3, 2)
    assert int(joined["sent"]) == 7
    write_part(part_path(tmp_path, 4, 0), a)
    write_part(part_path(tmp_path, 4, 1), b)
    write_part(part_path(tmp_path, 40, 0), b)  # another agent's part, not agent 4's
    (tmp_path / "agent-4.part-000002.msgpack").write_bytes(b"\x93junk")  # a torn part is skipped
    f = load_agent_file(tmp_path, 4)
    assert f is not None and f["t"].tolist() == [0.0, 0.1, 0.2]
    assert str(f["status"]) == LOST and "t = 0.2 s" in str(f["detail"])
    assert agent_ids(tmp_path) == [4, 40]
    # The whole file wins, and writing it removes the parts.
    write_whole(tmp_path, 4, {**b, "status": np.str_("done")})
    assert parts_of(tmp_path, 4) == [] and len(parts_of(tmp_path, 40)) == 1
    assert str(load_agent_file(tmp_path, 4)["status"]) == "done"  # type: ignore[index]
    assert load_agent_file(tmp_path, 5) is None


def test_a_part_round_trips_its_arrays_and_scalars() -> None:
    arrays = {"x": np.arange(6.0).reshape(3, 2), "n": np.int64(5), "s": np.str_("done"), "f": np.float32([1, 2])}
    back = unpack(pack(arrays))
    assert back.keys() == arrays.keys()
    for k, v in arrays.items():
        np.testing.assert_array_equal(back[k], v)
        assert np.asarray(back[k]).dtype == np.asarray(v).dtype
    assert str(back["s"]) == "done" and int(back["n"]) == 5
    with pytest.raises(ValueError, match="not an agent part file"):
        unpack(b"\x01\x02")


def test_a_failed_write_names_the_file_not_its_temporary(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(OSError) as err:
        write_npz(blocker / "agent-1.npz", {"t": np.zeros(1)})
    assert err.value.filename == str(blocker / "agent-1.npz")


@pytest.fixture(scope="module")
def killed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The same memory-bus run twice: whole, and with agent 3 never writing its whole file (as if SIGKILLed)."""
    scn = load(FILTER, SETS)
    whole, cut = tmp_path_factory.mktemp("whole"), tmp_path_factory.mktemp("cut")
    settings = dataclasses.replace(node_settings(scn, "eq", out_dir=str(whole)), flush_s=0.1)
    run_memory_nodes(scn, whole, settings)
    real_write = Node._write

    def write_unless_3(self: Node, status: str, detail: str) -> Path | None:
        return None if self.spec.id == 3 else real_write(self, status, detail)

    mp = pytest.MonkeyPatch()
    mp.setattr(Node, "_write", write_unless_3)
    try:
        run_memory_nodes(scn, cut, dataclasses.replace(settings, out_dir=str(cut)))
    finally:
        mp.undo()
    return whole, cut


def test_parts_hold_a_prefix_of_what_the_whole_file_holds(killed: tuple[Path, Path]) -> None:
    whole, cut = killed
    full, part = load_agent_file(whole, 3), load_agent_file(cut, 3)
    assert full is not None and part is not None
    assert parts_of(whole, 3) == [] and len(parts_of(cut, 3)) >= 2
    n = len(part["t"])
    assert 0 < n <= len(full["t"])
    for key in ("t", "x", "v", "theta_hat", "p", "q"):
        np.testing.assert_array_equal(part[key], full[key][:n])
    assert str(part["status"]) == LOST and int(part["sent"]) <= int(full["sent"])


def test_an_incomplete_run_is_measured_over_what_it_covered(killed: tuple[Path, Path]) -> None:
    whole, cut = killed
    scn = load(FILTER, SETS)
    res_full, _ = assemble(scn, whole, 0.0)
    res_cut, extra = assemble(scn, cut, 0.0)
    assert res_full.complete and not res_cut.complete
    assert extra["processes"]["3"]["status"] == LOST
    s_full, s_cut = summary(scn, res_full), summary(scn, res_cut)
    assert s_full["metrics_over"] == {"samples": 61, "of": 61, "until_s": pytest.approx(0.6), "partial": False}
    over = s_cut["metrics_over"]
    n = len(load_agent_file(cut, 3)["t"])  # type: ignore[index]
    assert over["partial"] is True and over["samples"] == n and over["until_s"] == pytest.approx(res_cut.t[n - 1])
    # Over the covered samples the metrics are those of the whole run cut there.
    from sim.results.metrics import summarise

    expect = summarise(res_full.t[:n], res_full.x[:n], res_full.r[:n], res_full.r_avg[:n], scn.run.tail_from, False)
    assert s_cut["metrics"] == expect


def test_an_agent_that_cannot_write_its_file_says_so_in_one_line(tmp_path: Path) -> None:
    scn = load(FILTER, ["run.T=0.05", "run.tail_from=0.0", "run.sample_dt=0.01"])
    blocker = tmp_path / "file"
    blocker.write_text("")  # a file where the agents' folder should be: every write fails
    out = blocker / "agents"
    outcomes = run_memory_nodes(scn, out, node_settings(scn, "eq", out_dir=str(out)))
    for i, o in outcomes.items():
        assert o.status == "error" and o.exit_code == 1 and o.path is None
        assert o.detail == f"agent {i}: cannot write {out / f'agent-{i}.npz'}: Not a directory", o.detail
