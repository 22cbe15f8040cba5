"""hetdat sweep: grids, batching, resuming, bad input, parallel, Dask and networked runs."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from agents.wire.messages import encode_filter
from sim.cli import main
from sim.engine.batch import simulate, simulate_batch
from sim.results.intervals import mean_ci, t_quantile_975
from sim.results.summary import summary
from sim.study.columns import TIMING_COLUMNS
from sim.study.grid import SweepError, parse_grid_args, split_values, toml_value
from sim.study.plan import make_plan, make_tasks
from sim.study.store import read_results
from sim.study.sweep import run_sweep

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "examples" / "paper.toml"
IMPAIRED = ROOT / "examples" / "impaired.toml"
SHORT = ["algorithm.mode=robust", "run.T=1.0", "run.tail_from=0.5", "run.sample_dt=0.01"]
GRID = {
    "network.comm.delay.value": [0.0, 0.005],
    "network.comm.loss.p": [0.0, 0.3],
    "algorithm.id": [1, 2],
    "network.sensing.noise.std": [0.0, 0.001],
}
HETDAT = [sys.executable, "-m", "sim.cli"]


def _model_view(rows: list[dict]) -> list[dict]:
    """Rows without the columns that depend on the machine (wall times, worker)."""
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


def _json_rows(path: Path) -> list[dict]:
    return read_results(path)


# --------------------------------------------------------------------------- grid text
def test_values_split_outside_brackets_and_quotes():
    assert split_values("0,0.005, 0.02") == ["0", "0.005", "0.02"]
    assert split_values('[1, 2],[3,4],"a,b"') == ["[1, 2]", "[3,4]", '"a,b"']
    assert split_values("[{from=3,to=4,loss={p=0.2}}],[]") == ["[{from=3,to=4,loss={p=0.2}}]", "[]"]


def test_grid_arguments_parse_as_toml_values():
    g = parse_grid_args(["network.comm.loss.p=0,0.1", "algorithm.mode=robust,paper", "agents.1.x0=[1.0, 2.0]"])
    assert g == {"network.comm.loss.p": [0, 0.1], "algorithm.mode": ["robust", "paper"], "agents.1.x0": [[1.0, 2.0]]}


@pytest.mark.parametrize("v", [0, 0.005, 1e-3, True, "robust", [1.0, 2.5], {"p": 0.2, "kind": "bernoulli"}, []])
def test_toml_value_round_trips(v):
    assert parse_grid_args([f"k={toml_value(v)}"])["k"] == [v]


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("grid", "needle"),
    [
        ("run.dtt=0.001,0.002", "unknown key 'dtt'"),
        ("run.dt=fast", "run.dt"),
        ("network.comm.noise.std=0.1", "noise"),
        ("agents.9.beta=30", "no agent with id 9"),
        ("algorithm.id=1,3", "algorithm.id"),
        ("network.comm.loss.p=0,1.5", "[0, 1]"),
        ("network.comm.loss.p", "KEY=V1,V2"),
        ("network.comm.loss.p=0,,1", "empty value"),
    ],
)
def test_bad_grid_keys_and_values_are_one_line_and_exit_2_before_anything_runs(tmp_path, capsys, grid, needle):
    out = tmp_path / "sweep"
    code = main(["sweep", str(PAPER), *sum((["--set", s] for s in SHORT), []), "--grid", grid, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1, err
    assert needle in err and err.startswith("hetdat sweep: ")
    assert not out.exists()


def test_bad_sweep_table_is_one_line(tmp_path, capsys):
    scn = tmp_path / "s.toml"
    scn.write_text(PAPER.read_text() + '\n[sweep]\nrepeat = 2\ngrid = { "run.T" = 1.0 }\n')
    assert main(["sweep", str(scn), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "expected a list" in err


def test_repeat_must_be_positive(tmp_path, capsys):
    assert main(["sweep", str(PAPER), "--grid", "run.T=1", "--repeat", "0", "--out", str(tmp_path / "o")]) == 2
    assert "--repeat" in capsys.readouterr().err


# --------------------------------------------------------------------------- equivalences
def test_one_cell_sweep_equals_hetdat_sim_bit_for_bit(tmp_path, capsys):
    sets = ["run.T=2.0", "run.tail_from=1.0"]
    set_args = sum((["--set", s] for s in sets), [])
    assert main(["sim", str(IMPAIRED), *set_args, "--json", "--no-figure", "--out", str(tmp_path / "sim")]) == 0
    sim = json.loads(capsys.readouterr().out)
    assert main(["sweep", str(IMPAIRED), *set_args, "--grid", "run.seed=0", "--out", str(tmp_path / "sw")]) == 0
    (row,) = _json_rows(tmp_path / "sw")
    assert sim["impairments"]["impaired"]
    for m, v in sim["metrics"].items():
        assert row[m] == v, m
    for ch in ("sensing", "comm"):
        for c in ("offered", "delivered", "lost", "duplicated", "discarded_old", "stale_intervals", "stale_s"):
            assert row[f"impairments.{ch}.{c}"] == sim["impairments"][ch][c], (ch, c)
        for d, v in sim["impairments"][ch]["delay_s"].items():
            assert row[f"impairments.{ch}.delay_s.{d}"] == v
    assert row["diverged_at"] == sim["diverged_at"] and row["eps"] == sim["options"]["eps"]


def test_impaired_batch_equals_separate_runs_bit_for_bit():
    plan = make_plan(PAPER, SHORT, GRID)
    scns = [s for s, c in zip(plan.scenarios, plan.cells, strict=True) if c.values[2] == 2][:6]
    assert sum(not s.ideal_network for s in scns) >= 3
    batch = simulate_batch(scns)
    for b, s in enumerate(scns):
        one, part = simulate(s), batch.variant(b)
        for name in ("x", "v", "p", "q"):
            assert np.array_equal(getattr(one, name), getattr(part, name), equal_nan=True), name
        assert np.array_equal(one.link_counts.delay_hist, part.link_counts.delay_hist)


def test_batched_sweep_equals_cells_run_one_by_one(tmp_path):
    plan = make_plan(PAPER, SHORT, GRID, repeat=2)
    tasks = make_tasks(plan.cells, plan.scenarios, batch_size=64, jobs=1)
    # 32 runs, but Algorithm 1 ignores the comm channel and Algorithm 2 sensing: 12 distinct, in 2 batches.
    assert len(plan.cells) == 32 and [len(t.variants) for t in tasks] == [8, 4]
    res = run_sweep(plan, tmp_path / "sw", jobs=1, batch_size=64, progress=False)
    assert len(res.rows) == 32 and res.distinct_runs == 12
    for row, cell, scn in zip(res.rows, plan.cells, plan.scenarios, strict=True):
        assert (row["cell"], row["rep"]) == cell.key and row["seed"] == cell.seed
        one = summary(scn, simulate(scn))
        for m, v in one["metrics"].items():
            assert row[m] == v, (cell, m)
        for ch in ("sensing", "comm"):
            assert row[f"impairments.{ch}.lost"] == one["impairments"][ch]["lost"]
            assert row[f"impairments.{ch}.delay_s.mean"] == one["impairments"][ch]["delay_s"]["mean"]
        assert [row[k] for k in plan.keys] == list(cell.values)
    # the impaired cells really are impaired, and loss shows in the counts
    lossy = [r for r in res.rows if r["algorithm"] == 2 and r["network.comm.loss.p"] == 0.3]
    assert lossy and all(r["impairments.comm.lost"] > 0 for r in lossy)


def test_a_diverging_cell_gives_the_same_row_in_any_batch(tmp_path):
    study = ROOT / "examples" / "study-sensing-vs-comm.toml"
    sets = ["run.dt=1e-3", "run.T=12", "run.tail_from=6", "network.sensing.every=1", "algorithm.eps=0.0625"]
    sets += ['network.sensing.loss={kind="bernoulli", p=0.05}', "network.sensing.stale_after=0.0015"]
    sets += ['network.sensing.noise={kind="gaussian", std=0.0}']  # white noise per step, as measured
    sets += ["run.seed=3"]  # seeds 3 and 5 of the noisy cell diverge near 11.7 s, 4 runs to the end
    one = {"algorithm.id": [1], "algorithm.adaptation": ["gradient"], "network.sensing.every_s": [0]}
    one |= {"network.comm.delay.value": [0.0], "network.comm.loss.p": [0.0], "network.comm.every_s": [0]}
    plan = make_plan(study, sets, {**one, "network.sensing.noise.std": [0.0, 0.003]}, repeat=3)
    assert [len(t.variants) for t in make_tasks(plan.cells, plan.scenarios, batch_size=4, jobs=1)] == [4, 2]
    alone = run_sweep(plan, tmp_path / "b1", jobs=1, batch_size=1, progress=False)
    batched = run_sweep(plan, tmp_path / "b4", jobs=1, batch_size=4, progress=False)
    assert [r["batch_runs"] for r in batched.rows] == [4, 4, 4, 4, 2, 2]
    diverged = [r for r in batched.rows if r["diverged_at"] is not None]
    assert len(diverged) == 2 and all(0 < r["steps_done"] < 12_000 for r in diverged)
    assert _model_view(batched.rows) == _model_view(alone.rows)


def test_parallel_sweep_equals_sequential(tmp_path):
    plan = make_plan(PAPER, SHORT, GRID)
    seq = run_sweep(plan, tmp_path / "seq", jobs=1, progress=False)
    par = run_sweep(plan, tmp_path / "par", jobs=2, batch_size=3, progress=False)
    assert par.tasks > 2
    assert _model_view(par.rows) == _model_view(seq.rows)
    # run by the pool's processes, not this one (how many of them got work depends on the machine's load)
    assert str(os.getpid()) not in {r["worker"].rsplit(":", 1)[1] for r in par.rows}


def test_files_agree_and_seeds_and_intervals(tmp_path):
    plan = make_plan(PAPER, [*SHORT, "run.seed=10"], {"network.comm.loss.p": [0.3], "algorithm.id": [2]}, repeat=3)
    run_sweep(plan, tmp_path / "sw", jobs=1, progress=False)
    rows = _json_rows(tmp_path / "sw")
    assert [r["seed"] for r in rows] == [10, 11, 12]
    te = [r["tracking_error_max_tail"] for r in rows]
    assert len(set(te)) == 3  # the seeds' loss draws differ
    cells = json.loads((tmp_path / "sw" / "cells.json").read_text())["cells"]
    (c,) = cells
    assert c["n"] == 3 and c["tracking_error_max_tail.mean"] == pytest.approx(np.mean(te), rel=1e-15)
    half = t_quantile_975(2) * np.std(te, ddof=1) / np.sqrt(3)
    assert c["tracking_error_max_tail.ci95"] == pytest.approx(half, rel=1e-12)
    import csv

    with open(tmp_path / "sw" / "results.csv") as fh:
        csv_rows = list(csv.DictReader(fh))
    assert [float(r["tracking_error_max_tail"]) for r in csv_rows] == te
    assert "network.comm.loss.p" in csv_rows[0] and "comm_bytes_per_agent_s" in csv_rows[0]


def test_student_t_quantile():
    # the tabulated values t_{0.975} for 1, 2, 4 and 30 degrees of freedom
    for df, want in ((1, 12.706204736), (2, 4.302652730), (4, 2.776445105), (30, 2.042272456)):
        assert t_quantile_975(df) == pytest.approx(want, abs=2e-8)
    assert mean_ci([1.0, None]) == (None, None)
    assert mean_ci([2.0]) == (2.0, None)


def test_messages_and_bytes_per_agent_per_second(tmp_path):
    plan = make_plan(
        PAPER, SHORT, {"algorithm.id": [1, 2], "network.sensing.every": [1, 5], "network.comm.loss.p": [0.0, 0.5]}
    )
    rows = run_sweep(plan, tmp_path / "sw", jobs=1, progress=False).rows
    scn = plan.scenarios[0]
    steps, n_links = scn.run.n_steps, 2 * len(scn.edges)
    per_agent_s = n_links / (len(scn.agents) * scn.run.T)
    for r in rows:
        if r["algorithm"] == 1:
            every = r["network.sensing.every"]
            assert r["sensing_msgs_per_agent_s"] == pytest.approx(per_agent_s * -(-steps // every), rel=1e-12)
            assert r["comm_msgs_per_agent_s"] == 0 and r["sensing_bytes_per_agent_s"] == 0
        else:
            # one filter message per step to each neighbour, offered whether or not it is then lost
            assert r["comm_msgs_per_agent_s"] == pytest.approx(per_agent_s * steps, rel=1e-12)
            size = r["comm_bytes_per_agent_s"] / r["comm_msgs_per_agent_s"]
            lo = len(encode_filter(1, 0, 0.0, [0.0, 0.0], [0.0, 0.0], 0.0))
            hi = len(encode_filter(6, steps, 1.0, [0.0, 0.0], [0.0, 0.0], 0.0))
            assert lo < size <= hi
            assert r["sensing_msgs_per_agent_s"] == 0


def test_plain_progress_lines_when_not_a_terminal(tmp_path):
    plan = make_plan(PAPER, SHORT, {"algorithm.id": [1, 2]})
    buf = io.StringIO()
    run_sweep(plan, tmp_path / "sw", jobs=1, stream=buf)
    lines = buf.getvalue().splitlines()
    assert lines[0].endswith("0/2 runs done, 2 to go")
    assert any("2/2" in ln and "algorithm.id=2" in ln for ln in lines[1:]), lines


# --------------------------------------------------------------------------- the [sweep] table
def test_sweep_table_in_the_scenario_file(tmp_path):
    scn = tmp_path / "s.toml"
    scn.write_text(
        PAPER.read_text()
        + '\n[sweep]\nrepeat = 2\n[sweep.grid]\n"algorithm.id" = [1, 2]\nnetwork.comm.loss.p = [0.0, 0.1, 0.3]\n'
    )
    plan = make_plan(scn, SHORT)
    assert plan.keys == ("algorithm.id", "network.comm.loss.p") and plan.repeat == 2 and len(plan.cells) == 12
    # --grid replaces the file's key of that name, --repeat its repeat
    plan = make_plan(scn, SHORT, {"network.comm.loss.p": [0.5]}, repeat=1)
    assert plan.grid == {"algorithm.id": [1, 2], "network.comm.loss.p": [0.5]} and len(plan.cells) == 2


# --------------------------------------------------------------------------- the folder
def test_rerun_resumes_grows_and_changed_set_items_are_refused(tmp_path, capsys):
    args = ["sweep", str(PAPER), *sum((["--set", s] for s in SHORT), []), "--out", str(tmp_path / "sw")]
    assert main([*args, "--grid", "algorithm.id=1,2", "--jobs", "1"]) == 0
    first = _json_rows(tmp_path / "sw")
    capsys.readouterr()
    assert main([*args, "--grid", "algorithm.id=1,2", "--jobs", "1"]) == 0
    assert "0 run now, 2 before" in capsys.readouterr().err
    assert _json_rows(tmp_path / "sw") == first
    # a grid the folder already covers is no longer refused (sweeps grow): nothing to run
    assert main([*args, "--grid", "algorithm.id=1", "--jobs", "1"]) == 0
    assert "0 run now, 2 before" in capsys.readouterr().err
    assert _json_rows(tmp_path / "sw") == first
    assert main([*args, "--set", "run.T=0.5", "--grid", "algorithm.id=1,2"]) == 2
    assert "--set items differs" in capsys.readouterr().err
    assert main([*args, "--grid", "algorithm.id=1", "--force", "--jobs", "1"]) == 0
    assert [r["algorithm"] for r in _json_rows(tmp_path / "sw")] == [1]


def test_changed_scenario_is_refused(tmp_path, capsys):
    scn = tmp_path / "s.toml"
    scn.write_text(PAPER.read_text())
    args = ["sweep", str(scn), *sum((["--set", s] for s in SHORT), []), "--grid", "algorithm.id=1"]
    assert main([*args, "--out", str(tmp_path / "sw")]) == 0
    scn.write_text(PAPER.read_text().replace("beta = 25.0", "beta = 26.0"))
    assert main([*args, "--out", str(tmp_path / "sw")]) == 2
    assert "scenario differs" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.timeout(900)  # three sweeps as subprocesses: minutes when the two cores are shared
@pytest.mark.parametrize("jobs", [1, 2])
def test_sigterm_then_the_same_command_gives_every_cell_once(tmp_path, jobs):
    sets = sum((["--set", s] for s in ["algorithm.mode=robust", "run.T=3.0", "run.tail_from=1.5"]), [])
    grid = ["--grid", "network.comm.loss.p=0,0.1,0.2,0.3", "--grid", "algorithm.id=2", "--repeat", "2"]
    args = ["sweep", str(PAPER), *sets, *grid, "--jobs", str(jobs), "--batch-size", "1"]
    cmd = [*HETDAT, *args]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = tmp_path / "sw"
    hold = tmp_path / "hold"
    hold.mkdir()
    # the same sweep, but its batches after the first are held until the stop: it is running when signalled
    held = [sys.executable, "-m", "tests.held_sweep", str(hold), *args, "--out", str(out)]
    proc = subprocess.Popen(held, cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None:
        if any(hold.glob("held-*")) and (out / "results.json").exists() and _json_rows(out):
            break
        time.sleep(0.05)
    assert proc.poll() is None, f"the held sweep ended before it was stopped: {proc.communicate()[1]}"
    assert any(hold.glob("held-*")) and _json_rows(out), "no batch finished and none was held within 240 s"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM, err
    partial = _json_rows(out)
    assert 0 < len(partial) < 8 and "Run the same command again" in err
    done = subprocess.run([*cmd, "--out", str(out)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=400)
    assert done.returncode == 0, done.stderr
    rows = _json_rows(out)
    assert sorted((r["cell"], r["rep"]) for r in rows) == [(c, k) for c in range(4) for k in range(2)]
    clean = subprocess.run(
        [*cmd, "--out", str(tmp_path / "clean")], cwd=ROOT, env=env, capture_output=True, timeout=400
    )
    assert clean.returncode == 0
    assert _model_view(rows) == _model_view(_json_rows(tmp_path / "clean"))
    # the rows kept from before the stop are the ones written then, untouched
    kept = {(r["cell"], r["rep"]): r for r in rows}
    assert all(kept[(r["cell"], r["rep"])] == r for r in partial)


# --------------------------------------------------------------------------- Dask
def test_dask_local_cluster_sweep_equals_the_local_one(tmp_path):
    distributed = pytest.importorskip("distributed", reason="Dask's distributed is not installed (hetdat[cluster])")
    plan = make_plan(PAPER, SHORT, GRID)
    local = run_sweep(plan, tmp_path / "local", jobs=1, progress=False)
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=50
    ) as cluster:
        remote = run_sweep(plan, tmp_path / "dask", cluster=cluster.scheduler_address, batch_size=3, progress=False)
    assert remote.tasks > 2
    assert _model_view(remote.rows) == _model_view(local.rows)
    assert {r["worker"].rsplit(":", 1)[1] for r in remote.rows}.isdisjoint({str(os.getpid())})


def test_cluster_that_cannot_be_reached_is_one_line(tmp_path, monkeypatch):
    pytest.importorskip("distributed", reason="Dask's distributed is not installed (hetdat[cluster])")
    from sim.net.ports import free_port
    from sim.study import executors

    monkeypatch.setattr(executors, "CLUSTER_TIMEOUT_S", 2.0)

    addr = f"tcp://127.0.0.1:{free_port('127.0.0.1')}"
    plan = make_plan(PAPER, SHORT, {"algorithm.id": [1]})
    with pytest.raises(SweepError, match="cannot reach the Dask scheduler"):
        run_sweep(plan, tmp_path / "sw", cluster=addr, progress=False)


# --------------------------------------------------------------------------- networked
@pytest.mark.multiprocess
def test_networked_cells_agree_with_their_in_process_twins(tmp_path, capsys):
    scn = tmp_path / "s.toml"
    # a [sweep] table in the file: the agents get a copy without it
    scn.write_text(PAPER.read_text() + '\n[sweep]\ngrid = { "algorithm.id" = [1, 2] }\n')
    sets = ["algorithm.mode=robust", "run.T=0.3", "run.tail_from=0.1", "run.timeout_s=30"]
    args = ["sweep", str(scn), *sum((["--set", s] for s in sets), []), "--networked", "--out", str(tmp_path / "n")]
    assert main(args) == 0, capsys.readouterr().err
    rows = _json_rows(tmp_path / "n")
    assert [r["algorithm"] for r in rows] == [1, 2] and all(r["engine"] == "networked" for r in rows)
    for r in rows:
        assert r["twin_max_abs_diff"] <= 1e-9
        assert r["net_msgs_per_agent_s"] > 0
    twin = run_sweep(make_plan(scn, sets), tmp_path / "i", jobs=1, progress=False).rows
    for r, t in zip(rows, twin, strict=True):
        for m in ("tracking_error_max_tail", "mean_error_max_tail", "consensus_error_max_tail"):
            assert r[m] == pytest.approx(t[m], abs=1e-9)


@pytest.mark.multiprocess
def test_impaired_networked_cell_agrees_with_its_twin(tmp_path):
    sets = ["run.T=0.3", "run.tail_from=0.1", "run.timeout_s=30"]
    plan = make_plan(IMPAIRED, sets, {"network.comm.loss.p": [0.3]}, networked=True)
    rows = run_sweep(plan, tmp_path / "n", progress=False).rows
    assert rows[0]["impairments.comm.lost"] > 0
    assert rows[0]["twin_max_abs_diff"] <= 1e-9


# --------------------------------------------------------------------------- every finished run is kept
TINY = [*SHORT, "run.T=0.3", "run.tail_from=0.15", "algorithm.id=2"]


def test_each_run_is_logged_as_it_finishes_and_a_kill_loses_none_of_them(tmp_path):
    from sim.study.store import LOG, RESULTS_JSON, Store

    plan = make_plan(PAPER, TINY, {"network.comm.loss.p": [0.0, 0.1, 0.2]})
    out = tmp_path / "sw"
    res = run_sweep(plan, out, jobs=1, batch_size=1, progress=False)
    rows = {(r["cell"], r["rep"]): r for r in res.rows}
    # a sweep killed after two runs: results.json never rewritten, two lines in the log, the third torn
    (out / RESULTS_JSON).unlink()
    log = "".join(json.dumps(rows[k]) + "\n" for k in ((0, 0), (2, 0))) + json.dumps(rows[(1, 0)])[:40]
    (out / LOG).write_text(log)
    store = Store(out, plan)
    assert sorted(store.rows) == [(0, 0), (2, 0)] and store.rows[(2, 0)] == rows[(2, 0)]
    again = run_sweep(plan, out, jobs=1, batch_size=1, progress=False)
    assert (again.done_before, again.added) == (2, 1)
    assert _model_view(again.rows) == _model_view(res.rows)
    assert not (out / LOG).exists()  # folded into results.json at the end


def test_an_interrupt_keeps_every_run_that_finished(tmp_path):
    import threading

    plan = make_plan(PAPER, TINY, {"network.comm.loss.p": [0.0, 0.05, 0.1, 0.15, 0.2, 0.25]})
    stop = threading.Event()

    class StopAfter(io.StringIO):
        """A progress stream that sets the stop after the third progress line (the third run)."""

        def write(self, s: str) -> int:
            if s.count("last:") and self.getvalue().count("last:") >= 2:
                stop.set()
            return super().write(s)

    stream = StopAfter()
    res = run_sweep(plan, tmp_path / "sw", jobs=1, batch_size=1, stop=stop, stream=stream)
    assert res.interrupted and len(res.rows) == 3
    assert len(_json_rows(tmp_path / "sw")) == 3  # written, not only held
    assert "3/6" in stream.getvalue()  # progress moved run by run
    rest = run_sweep(plan, tmp_path / "sw", jobs=1, progress=False)
    assert (rest.done_before, rest.added, rest.interrupted) == (3, 3, False)


def test_finished_batches_waiting_when_the_stop_comes_are_written():
    import queue
    import threading

    from sim.study.executors import Interrupted, drain

    q: queue.Queue = queue.Queue()
    q.put((0, [{"cell": 0}]))
    q.put((1, [{"cell": 1}]))
    stop = threading.Event()
    stop.set()
    got: list = []
    with pytest.raises(Interrupted):
        drain(5, q, stop, got.extend)
    assert got == [{"cell": 0}, {"cell": 1}]


def test_the_default_batch_is_a_few_runs():
    from sim.study.plan import DEFAULT_BATCH

    plan = make_plan(PAPER, TINY, {"network.comm.loss.p": [0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35]})
    tasks = make_tasks(plan.cells, plan.scenarios, jobs=1)
    assert DEFAULT_BATCH <= 8 and max(len(t.variants) for t in tasks) == DEFAULT_BATCH
    assert len(tasks) == 8 // DEFAULT_BATCH


# --------------------------------------------------------------------------- a sweep grows
def test_new_grid_values_and_seeds_add_runs_without_force(tmp_path, capsys):
    args = ["sweep", str(PAPER), *sum((["--set", s] for s in TINY), []), "--out", str(tmp_path / "sw"), "--jobs", "1"]
    assert main([*args, "--grid", "network.comm.delay.value=0,0.002"]) == 0
    first = {(r["network.comm.delay.value"], r["seed"]): r for r in _json_rows(tmp_path / "sw")}
    capsys.readouterr()
    assert main([*args, "--grid", "network.comm.delay.value=0.004,0.001"]) == 0
    err = capsys.readouterr().err
    assert "2 run now, 2 before" in err and "grew" in err
    rows = _json_rows(tmp_path / "sw")
    assert [r["network.comm.delay.value"] for r in rows] == [0, 0.001, 0.002, 0.004]  # one sorted axis
    for r in rows:
        old = first.get((r["network.comm.delay.value"], r["seed"]))
        if old is not None:
            assert _model_view([{**r, "cell": 0}]) == _model_view([{**old, "cell": 0}])  # kept, not re-run
    assert main([*args, "--repeat", "2"]) == 0  # more seeds: every cell gets its second
    assert "4 run now, 4 before" in capsys.readouterr().err
    assert len(_json_rows(tmp_path / "sw")) == 8
    manifest = json.loads((tmp_path / "sw" / "sweep.json").read_text())
    assert manifest["identity"]["grid"] == {"network.comm.delay.value": [0, 0.001, 0.002, 0.004]}
    assert manifest["identity"]["repeat"] == 2


def test_a_new_grid_key_grows_the_sweep_when_the_scenario_sets_it(tmp_path, capsys):
    scn = tmp_path / "s.toml"
    extra = '\n[network.comm]\ndelay = { kind = "constant", value = 0.0 }\nloss = { kind = "bernoulli", p = 0.0 }\n'
    scn.write_text(PAPER.read_text() + extra)
    args = ["sweep", str(scn), *sum((["--set", s] for s in TINY), []), "--out", str(tmp_path / "sw"), "--jobs", "1"]
    assert main([*args, "--grid", "network.comm.delay.value=0,0.002"]) == 0
    capsys.readouterr()
    assert main([*args, "--grid", "network.comm.loss.p=0.3"]) == 0
    assert "2 run now, 2 before" in capsys.readouterr().err
    rows = _json_rows(tmp_path / "sw")
    got = sorted((r["network.comm.delay.value"], r["network.comm.loss.p"]) for r in rows)
    assert got == [(0, 0.0), (0, 0.3), (0.002, 0.0), (0.002, 0.3)]
    # a channel key the scenario does not set has the ideal channel's value (no duplicates): it grows too
    assert main([*args, "--grid", "network.comm.duplicate=0.2"]) == 0
    assert "4 run now, 4 before" in capsys.readouterr().err
    # a key without a known value in the folder's runs (an agent's own gain): one line says so
    assert main([*args, "--grid", "agents.1.beta=30"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--grid agents.1.beta: the runs already in" in err
    assert "the scenario does not set it" in err


def test_link_overrides_in_the_grid_as_lists_or_by_index(tmp_path):
    lossy = '[{from=3,to=4,channel="comm",loss={p=0.8}}]'
    g = parse_grid_args([f"network.links=[],{lossy}"])
    assert g == {"network.links": [[], [{"from": 3, "to": 4, "channel": "comm", "loss": {"p": 0.8}}]]}
    plan = make_plan(PAPER, TINY, g)
    assert [len(s.network.overrides) for s in plan.scenarios] == [0, 1]
    by_index = make_plan(PAPER, [*TINY, f"network.links={lossy}"], parse_grid_args(["network.links.0.loss.p=0.2,0.5"]))
    assert [s.network.overrides[0].model.loss.p for s in by_index.scenarios] == [0.2, 0.5]
    res = run_sweep(by_index, tmp_path / "sw", jobs=1, progress=False)
    assert [r["network.links.0.loss.p"] for r in res.rows] == [0.2, 0.5]


def test_a_delay_between_steps_is_warned_about_once_per_sweep(tmp_path, capsys):
    args = ["sweep", str(PAPER), *sum((["--set", s] for s in TINY), []), "--out", str(tmp_path / "sw"), "--jobs", "1"]
    assert main([*args, "--grid", "network.comm.delay.value=0.002,0.0035", "--grid", "network.comm.loss.p=0,0.1"]) == 0
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if "0.0035 s is not a whole number of steps" in ln]
    assert len(lines) == 1 and "uses 0.004 s (4 steps)" in lines[0] and "(2 of 4 runs)" in lines[0]


def test_a_networked_run_folder_is_named_by_its_values_not_its_cell_number():
    from sim.study.executors import cell_folder
    from sim.study.plan import Cell

    a = cell_folder(Cell(0, 0, (0.002, 2), 7, ()))
    assert a == cell_folder(Cell(5, 1, (0.002, 2.0), 7, ()))  # renumbered by a grown grid: the same folder
    assert a != cell_folder(Cell(0, 0, (0.004, 2), 7, ())) and a != cell_folder(Cell(0, 0, (0.002, 2), 8, ()))
    assert a.endswith("-seed7")


def test_workers_are_forked_only_from_a_process_without_other_threads():
    """A thread in the parent (a Dask client, a progress monitor) means spawned workers; none, forked from it."""
    import multiprocessing
    import threading

    from sim.study.executors import pool_context

    task = make_tasks(*_tiny_plan_runs(), jobs=1)[0]
    if "fork" in multiprocessing.get_all_start_methods() and threading.active_count() == 1:
        assert pool_context(task).get_start_method() == "fork"
    release = threading.Event()
    other = threading.Thread(target=release.wait)
    other.start()
    try:
        assert pool_context(task).get_start_method() == "spawn"
    finally:
        release.set()
        other.join()


def _tiny_plan_runs():
    plan = make_plan(PAPER, TINY)
    return plan.cells, plan.scenarios
