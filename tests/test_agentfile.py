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


# --------------------------------------------------------------------------- what the agent kept of every step
GOOD = {
    "steps_done": np.int64(100),
    "theta_hat_max": np.array([1.5, 0.25]),
    "first_bad": np.array([-1, -1, -1], dtype=np.int64),
    "theta_hat_max_log": np.array([[0.0, 1.0, 0.2], [7.0, 1.5, 0.2], [9.0, 1.5, 0.25]]),
}


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"theta_hat_max": np.array([1.5])}, "theta_hat_max"),  # a point mass has two parameters
        ({"theta_hat_max": np.array([1.5, np.nan])}, "theta_hat_max"),
        ({"theta_hat_max": np.array([1.5, -0.25])}, "theta_hat_max"),
        ({"theta_hat_max": np.array(["1.5", "0.25"])}, "theta_hat_max"),
        ({"first_bad": np.array([3.0, 1.0, 0.0])}, "first_bad"),  # not integers
        ({"first_bad": np.array([3, 1], dtype=np.int64)}, "first_bad"),
        ({"first_bad": np.array([101, 1, 0], dtype=np.int64)}, "first_bad"),  # after the agent's last step
        ({"first_bad": np.array([3, 3, 0], dtype=np.int64)}, "first_bad"),  # p under Algorithm 1
        ({"first_bad": np.array([3, 2, 2], dtype=np.int64)}, "first_bad"),  # theta_hat[2] of two
        ({"first_bad": np.array([3, 9, 0], dtype=np.int64)}, "first_bad"),
        ({"first_bad": np.array([-5, 0, 0], dtype=np.int64)}, "first_bad"),
        ({"theta_hat_max_log": np.zeros((0, 3))}, "theta_hat_max_log"),
        ({"theta_hat_max_log": np.array([[0.0, 1.0, 0.2], [9.0, 1.5, 0.3]])}, "theta_hat_max_log"),  # ends elsewhere
        ({"theta_hat_max_log": np.array([[9.0, 1.5, 0.25], [7.0, 1.5, 0.25]])}, "theta_hat_max_log"),  # steps back
        ({"theta_hat_max_log": np.array([[0.0, 2.0, 0.2], [9.0, 1.5, 0.25]])}, "theta_hat_max_log"),  # a max falls
        ({"theta_hat_max_log": np.array([[0.5, 1.5, 0.25]])}, "theta_hat_max_log"),  # not a step
        ({"theta_hat_max_log": np.array([[200.0, 1.5, 0.25]])}, "theta_hat_max_log"),  # after the last step
        ({"theta_hat_max_log": np.array([[0.0, 1.5, 0.25, 1.0]])}, "theta_hat_max_log"),
    ],
)
def test_a_malformed_step_record_is_refused_whole_naming_its_field(change: dict, field: str) -> None:
    from agents.wire.agentfile import stepped_fields

    good = stepped_fields(GOOD, 2, 2, 1)
    assert good.problem is None and good.first_bad is None and good.theta_hat_max.tolist() == [1.5, 0.25]
    assert stepped_fields({**GOOD, "first_bad": np.array([3, 2, 1])}, 2, 2, 1).first_bad == (3, 2, 1)
    assert stepped_fields({**GOOD, "first_bad": np.array([3, 4, 1])}, 2, 2, 2).first_bad == (3, 4, 1)  # q, Alg 2
    bad = stepped_fields({**GOOD, **change}, 2, 2, 1)
    assert bad.problem is not None and bad.problem.startswith(f"{field}: ")
    assert (bad.theta_hat_max, bad.first_bad, bad.log) == (None, None, None)


def test_a_file_without_step_records_is_read_from_its_samples() -> None:
    from agents.wire.agentfile import stepped_fields

    older = {k: v for k, v in GOOD.items() if k not in ("theta_hat_max", "first_bad")}
    assert stepped_fields(older, 2, 2, 1) == (None, None, None, None)


def test_a_tampered_agent_file_is_named_and_its_run_read_from_the_samples(
    killed: tuple[Path, Path], tmp_path: Path
) -> None:
    whole, _ = killed
    scn = load(FILTER, SETS)
    res, extra = assemble(scn, whole, 0.0)
    assert extra["faults"]["agent_file_fields"] == [] and res.theta_hat_max is not None
    assert {e["theta_hat_max_over"] for e in summary(scn, res)["adaptation"].values()} == {"steps"}
    for p in whole.glob("agent-*.npz"):
        (tmp_path / p.name).write_bytes(p.read_bytes())
    el = next(a.id for a in scn.agents if a.kind == "euler-lagrange")
    f = load_agent_file(tmp_path, el)
    assert f is not None
    write_whole(tmp_path, el, {**f, "theta_hat_max": np.array([1e300, -1.0])})
    res, extra = assemble(scn, tmp_path, 0.0)
    (note,) = extra["faults"]["agent_file_fields"]
    assert note.startswith(f"agent {el}'s file: theta_hat_max: expected 2 finite values >= 0") and "refused" in note
    assert res.theta_hat_max is None and res.complete
    assert {e["theta_hat_max_over"] for e in summary(scn, res)["adaptation"].values()} == {"samples"}
    from sim.net.assemble import degradation

    degraded, notes = degradation(scn, res.complete, extra["faults"])
    assert note in notes and not degraded  # named; the run's samples are what they were


def test_an_agent_file_that_is_not_a_zip_reads_as_missing(tmp_path: Path) -> None:
    (tmp_path / "agent-3.npz").write_bytes(b"PK\x03\x04" + b"\x00" * 40)  # a zip's magic, then no archive
    assert load_agent_file(tmp_path, 3) is None
