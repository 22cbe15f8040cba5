"""Bad input, everywhere: every case is one line on stderr naming the field or path and the fix, exit code 2.

The cases one by one (a binary or a folder for the scenario, an ``--out`` that
cannot hold files, a run too large for this machine, a name that would leave ``out/``, a
write that fails), the memory estimate against what the engine really allocates, and a
Hypothesis test that mutates the shipped examples and asserts that ``hetdat sim`` either
runs them or refuses them in one line naming a field.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import re
import tempfile
import tomllib
import tracemalloc
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sim.engine.batch import simulate
from sim.results.paths import default_out, output_dir, safe_name
from sim.scenario import budget
from sim.scenario.fields import ScenarioError
from sim.scenario.model import load
from sim.study.grid import toml_value
from tests.clirun import run_cli
from tests.npz import read_npz

ROOT = Path(__file__).resolve().parent.parent
PAPER = str(ROOT / "examples" / "paper.toml")
FILTER = str(ROOT / "examples" / "paper-filter.toml")
EXAMPLES = sorted((ROOT / "examples").glob("*.toml"))
SHORT = ["--set", "run.T=0.01", "--set", "run.tail_from=0"]
# A path no one can create, not even root (tests may run as root, whom chmod does not stop).
UNCREATABLE = "/proc/hetdat-test"


def assert_one_line(err: str, *needles: str) -> None:
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert "Traceback" not in err
    for n in needles:
        assert n in err, (n, err)


# --------------------------------------------------------------------------- the scenario file
def test_binary_scenario_file(tmp_path: Path) -> None:
    f = tmp_path / "bin.toml"
    f.write_bytes(b'name = "x"\n\x89PNG\r\n\x1a\n\xff\xfe')
    code, _, err = run_cli(["sim", str(f), "--out", str(tmp_path / "o")])
    assert code == 2
    assert_one_line(err, f"hetdat sim: {f}: not a text file (byte 0x89 at offset 11 is not UTF-8)", "TOML file")
    assert not (tmp_path / "o").exists()


def test_scenario_path_that_is_a_folder(tmp_path: Path) -> None:
    code, _, err = run_cli(["sim", str(tmp_path), "--out", str(tmp_path / "o")])
    assert code == 2
    assert_one_line(err, f"{tmp_path}: is a folder, not a scenario file; give a TOML file")


# --------------------------------------------------------------------------- --out
def _bad_outs(tmp_path: Path) -> list[tuple[str, str]]:
    afile = tmp_path / "afile"
    afile.write_text("not a folder\n")
    return [
        (str(afile), f"--out {str(afile)!r}: is a file, not a folder"),
        (str(afile / "sub"), f"--out {str(afile / 'sub')!r}: {str(afile)!r} is a file, so no folder can be made in it"),
        (UNCREATABLE, f"--out {UNCREATABLE!r}: cannot create the folder ("),
    ]


@pytest.mark.parametrize("command", ["sim", "run", "demo"])
def test_out_that_cannot_hold_files(command: str, tmp_path: Path) -> None:
    for out, needle in _bad_outs(tmp_path):
        argv = ["demo", "--out", out] if command == "demo" else [command, PAPER, "--out", out, *SHORT]
        code, stdout, err = run_cli(argv)
        assert code == 2, (out, err)
        assert_one_line(err, f"hetdat {command}: {needle}", "give --out a folder you can write to")
        assert stdout == ""  # nothing ran
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_output_dir_creates_and_probes(tmp_path: Path) -> None:
    d = output_dir(tmp_path / "a" / "b", "ignored")
    assert d.is_dir() and list(d.iterdir()) == []  # the probe file is gone
    with pytest.raises(ScenarioError, match="from the scenario's name"):
        with contextlib.chdir(tmp_path):
            Path("out").write_text("a file where the folder of outputs goes\n")
            output_dir(None, "x")


# --------------------------------------------------------------------------- the name
@pytest.mark.parametrize(
    ("name", "safe"),
    [
        ("../../x", "x"),
        ("/etc/passwd", "etc-passwd"),
        (".hidden", "hidden"),
        ("paper example/2", "paper-example-2"),
        ("-rf", "rf"),
        ("..", "scenario"),
        ("", "scenario"),
        ("ok_name-1.2", "ok_name-1.2"),
        ("\u00e9t\u00e9", "t-"),
        ("a" * 300, "a" * 100),
    ],
)
def test_safe_name(name: str, safe: str) -> None:
    assert safe_name(name) == safe
    assert default_out(name, "-run") == Path("out") / f"{safe}-run"


def test_name_cannot_write_outside_the_output_root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    code, _, err = run_cli(["sim", PAPER, "--set", "name=../../x", "--no-figure", *SHORT])
    assert code == 0, err
    summ = json.loads((work / "out" / "x" / "summary.json").read_text())
    assert summ["scenario"] == "../../x"  # the label is kept as written
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a"]


@pytest.mark.parametrize("name", ['""', "1", "[1]"])
def test_name_must_be_a_non_empty_string(name: str) -> None:
    code, _, err = run_cli(["sim", PAPER, "--set", f"name={name}", *SHORT])
    assert code == 2
    assert_one_line(err, "hetdat sim: name: expected a non-empty string")


def test_a_dollar_in_the_name_is_not_mathtext(tmp_path: Path) -> None:
    code, _, err = run_cli(["sim", PAPER, "--set", 'name="cost $x_1$ and $"', "--out", str(tmp_path), *SHORT])
    assert code == 0, err
    assert (tmp_path / "trajectories.png").stat().st_size > 1000


# --------------------------------------------------------------------------- too large, too long
HUGE = ["--set", "run.T=1e9", "--set", "run.dt=1e-6"]


@pytest.mark.parametrize("command", ["sim", "run"])
def test_run_too_large_for_memory_is_refused_before_anything_runs(command: str, tmp_path: Path) -> None:
    out = tmp_path / "o"
    code, stdout, err = run_cli([command, PAPER, *HUGE, "--out", str(out)])
    assert code == 2
    assert_one_line(err, f"hetdat {command}: run: needs about ", " is available; ", "1e10 samples of 6 agents")
    fix = "raise run.sample_dt or shorten run.T" if command == "sim" else "shorten run.T or raise run.dt"
    assert err.rstrip().endswith(fix)
    assert stdout == "" and not out.exists()


def test_step_count_that_could_not_finish_is_refused() -> None:
    code, _, err = run_cli(["sim", PAPER, *HUGE, "--set", "run.sample_dt=1e8"])
    assert code == 2
    assert_one_line(
        err,
        "hetdat sim: run.dt: T / dt = 1e15 steps would take at least 31.7 years even at 1 us a step",
        "shorten run.T or raise run.dt",
    )


def test_step_count_that_overflows_is_refused() -> None:
    scn = load(PAPER, ["run.T=1e300", "run.dt=1e-300", "run.sample_dt=1e300", "run.tail_from=0"])
    with pytest.raises(ScenarioError, match=r"run\.dt: T / dt = .* is too many steps to count"):
        budget.check(scn)


def test_memory_message_names_the_estimate_the_available_memory_and_the_fix() -> None:
    scn = load(PAPER, ["run.sample_dt=1e-3"])
    est = budget.check(scn, available=10**12)
    assert budget.check(scn, available=est.total) == est
    with pytest.raises(ScenarioError) as info:
        budget.check(scn, available=est.total // 3)
    big = max(est.parts, key=est.parts.__getitem__)  # a per-sample part: the engine's chunk is CHUNK_STEPS at most
    assert big in ("result arrays", "writing the outputs")
    assert str(info.value) == (
        f"run: needs about {budget.human(est.total)} of memory for 100001 samples of 6 agents over 100000 steps "
        f"(the largest part, {big}: {budget.human(est.parts[big])}) "
        f"but {budget.human(est.total // 3)} is available; raise run.sample_dt or shorten run.T"
    )


def test_estimate_of_the_examples() -> None:
    paper = load(PAPER)
    sim, run = budget.estimate(paper, mode="sim"), budget.estimate(paper, mode="run")
    assert (sim.n_steps, sim.n_samples) == (100_000, 1001)
    assert 2 * 2**20 < sim.total < 80 * 2**20  # chunks of budget.CHUNK_STEPS steps, the engine's
    one_chunk = load(PAPER, [f"run.T={budget.CHUNK_STEPS * 1e-3}", "run.tail_from=4"])
    assert sim.parts["step chunks"] == budget.estimate(one_chunk, mode="sim").parts["step chunks"]
    assert 8 * 60 * 2**20 < run.total < 600 * 2**20  # 6 agents, a router and a recorder
    huge = load(PAPER, ["run.T=1e9", "run.dt=1e-6"])
    big = budget.estimate(huge, mode="sim")
    assert big.n_samples == 10**10 + 1
    # Recorded samples alone: 1e10 samples x 6 agents x (x, v, theta_hat: 6 values) x 8 bytes.
    assert big.parts["recorded samples"] == 8 * (10**10 + 1) * 6 * 6
    assert big.total > 2**40
    assert budget.estimate(paper, batch=4).total > sim.total
    with pytest.raises(ValueError, match="mode"):
        budget.estimate(paper, mode="fast")


def test_available_memory_is_known_here() -> None:
    avail = budget.available_bytes()
    assert avail is not None and 2**20 < avail < 2**50


@pytest.mark.parametrize(
    ("path", "sets"),
    [
        (FILTER, []),
        (PAPER, ["algorithm.mode=robust"]),
        (str(ROOT / "examples" / "impaired.toml"), []),
    ],
)
def test_estimate_against_what_the_engine_allocates(path: str, sets: list[str]) -> None:
    # A sample every step: the recorded arrays dominate, as in a run that needs the estimate.
    scn = load(path, ["run.T=1", "run.tail_from=0.5", "run.sample_dt=1e-3", *sets])
    est = budget.estimate(scn, mode="sim", figure=False)
    # The compiled engine loaded (or compiled) first: the estimate is of the run's arrays, not of numba's code.
    simulate(load(path, ["run.T=0.01", "run.tail_from=0", *sets]))
    tracemalloc.start()
    try:
        simulate(scn)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert 0.7 * peak < est.total < 2.0 * peak, (budget.human(est.total), budget.human(peak))


# --------------------------------------------------------------------------- writing the outputs
def test_failed_write_is_one_line_and_keeps_earlier_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import sim.results.outputs as report

    assert run_cli(["sim", PAPER, "--out", str(tmp_path), *SHORT])[0] == 0
    before = (tmp_path / "summary.json").read_text()

    def full(*_: Any) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(report, "plot_trajectories", full)
    code, _, err = run_cli(["sim", PAPER, "--out", str(tmp_path), "--set", "run.T=0.02", "--set", "run.tail_from=0"])
    assert code == 2
    png = str(tmp_path / "trajectories.png")
    assert_one_line(err, f"hetdat sim: {png!r}: cannot write it (No space left on device, ENOSPC)", "give --out")
    # The data and the summary are written before the figure, so a failed figure leaves the new run's
    # trajectory and summary whole, no figure of the run before beside them, and no temporary.
    assert read_npz(tmp_path / "trajectory.npz")["x"].shape[0] == 21  # T = 0.02 s, every step (11 before)
    after = json.loads((tmp_path / "summary.json").read_text())
    assert after != json.loads(before) and after["T"] == 0.02
    assert not (tmp_path / "trajectories.png").exists() and not (tmp_path / "trajectories.pdf").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_any_other_os_error_is_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    import sim.engine.command as report

    def gone(*_: Any, **__: Any) -> None:
        raise PermissionError(errno.EACCES, "Permission denied", "/some/file")

    monkeypatch.setattr(report, "run_in_process", gone)
    code, _, err = run_cli(["sim", PAPER, *SHORT, "--out", tempfile.gettempdir()])
    assert code == 2
    assert_one_line(err, "hetdat sim: '/some/file': Permission denied, EACCES")


# --------------------------------------------------------------------------- mutated examples (Hypothesis)
def to_toml(raw: dict[str, Any]) -> str:
    """A scenario dict as TOML, every top-level value inline (tomllib reads it back as the same dict)."""
    return "".join(f"{json.dumps(k)} = {toml_value(v)}\n" for k, v in raw.items())


RAWS = {p.name: tomllib.loads(p.read_text()) for p in EXAMPLES}

BAD_VALUES = st.sampled_from(
    [-1, 0, -2.5, 0.0, 1e300, -1e300, 10**30, math.nan, math.inf, -math.inf, "fast", "", True, [], {}, [1.0, "a"]]
)


def _leaves(node: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every key path into ``node`` (tables and lists), the node itself excluded."""
    out = []
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        out.append((*path, k))
        out += _leaves(v, (*path, k))
    return out


def _tables(node: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    return [p for p in [(), *_leaves(node)] if isinstance(_get(node, p), dict)]


def _get(node: Any, path: tuple[Any, ...]) -> Any:
    for k in path:
        node = node[k]
    return node


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    """A shipped example, mutated one to three times, as the bytes of a file."""
    raw = json.loads(json.dumps(RAWS[draw(st.sampled_from(sorted(RAWS)))]))  # a deep copy
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["value", "drop", "unknown", "graph", "agents", "name"]))
        leaves = _leaves(raw)
        keys = [p for p in leaves if isinstance(_get(raw, p[:-1]), dict)]
        if kind == "value" and leaves:  # a wrong type or range
            path = draw(st.sampled_from(leaves))
            _get(raw, path[:-1])[path[-1]] = draw(BAD_VALUES)
        elif kind == "drop" and keys:  # a required (or optional) key gone
            path = draw(st.sampled_from(keys))
            del _get(raw, path[:-1])[path[-1]]
        elif kind == "unknown":
            table = _get(raw, draw(st.sampled_from(_tables(raw))))
            table[draw(st.sampled_from(["extra", "Dt", "betaa", "x0 "]))] = 1
        elif kind == "graph":
            graph = raw.setdefault("graph", {})
            edges = graph.get("edges") if isinstance(graph, dict) else None
            if isinstance(edges, list) and edges and isinstance(edges[0], list) and len(edges[0]) == 2:
                choice = draw(st.sampled_from(["self-loop", "missing", "disconnect", "duplicate"]))
                if choice == "self-loop":
                    edges.append([edges[0][0], edges[0][0]])
                elif choice == "missing":
                    edges.append([1, draw(st.sampled_from([0, 7, 99, -1]))])
                elif choice == "disconnect":
                    del edges[1:3]
                else:
                    edges.append(list(reversed(edges[0])))
        elif kind == "agents" and isinstance(raw.get("agents"), list) and raw["agents"]:
            agents = raw["agents"]
            if draw(st.booleans()):
                del agents[draw(st.integers(0, len(agents) - 1))]  # its edges now name a missing agent
            else:
                agents.append(json.loads(json.dumps(agents[0])))  # a duplicate id
        elif kind == "name":
            raw["name"] = draw(st.sampled_from(["../../x", "/abs", "", " ", "$x$", "a\nb", ".", 5]))
    data = to_toml(raw).encode()
    corrupt = draw(st.sampled_from(["none", "none", "byte", "truncate"]))
    if corrupt == "byte":  # not UTF-8 any more
        at = draw(st.integers(0, len(data)))
        data = data[:at] + draw(st.sampled_from([b"\xff", b"\xc3", b"\x80\x80", b"\xed\xa0\x80"])) + data[at:]
    elif corrupt == "truncate":
        data = data[: draw(st.integers(0, len(data)))]
    return data


# A message names a field when it starts with one: a dotted key or a table of the scenario (a sweep's
# grid keys quoted), --set or --out, or the scenario file's path.
_FIELD = re.compile(r'(scenario|name|run|algorithm|graph|agents|network|sweep)(\[\d+\]|\.[\w-]+|\."[^"]*")*: ')


@settings(
    max_examples=150,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(data=mutated())
def test_mutated_examples_run_or_fail_in_one_line_naming_a_field(data: bytes) -> None:
    with tempfile.TemporaryDirectory() as d:
        path, out = Path(d) / "scenario.toml", Path(d) / "out"
        path.write_bytes(data)
        code, _, err = run_cli(["sim", str(path), "--out", str(out), "--no-figure", *SHORT])
        if code in (0, 1):  # it ran (1: and diverged, which its summary says)
            summ = json.loads((out / "summary.json").read_text())
            assert summ["schema"] == 1 and summ["metrics"]["diverged"] == (code == 1)
            return
        assert code == 2, err
        assert_one_line(err)
        msg = err.removeprefix("hetdat sim: ")
        assert msg != err, err
        assert msg.startswith((str(path), "--set ", "--out ")) or _FIELD.match(msg), err


@pytest.mark.parametrize(
    ("table", "key", "value", "says"),
    [
        ((), "extra", 1, "sweep: unknown key 'extra'; allowed: grid, repeat"),
        (("grid",), "x0 ", 1, 'sweep.grid."x0 ": expected a list of values, e.g. [0, 0.1], got 1'),
        (("grid",), "network", {"Dt": 1}, 'sweep.grid."network.Dt": expected a list of values, e.g. [0, 0.1], got 1'),
    ],
)
def test_a_key_added_to_the_sweep_table_is_named_with_its_fix(
    table: tuple[str, ...], key: str, value: Any, says: str, tmp_path: Path
) -> None:
    """The mutation the hypothesis test draws at random, made on purpose: the message names the field and the fix."""
    raw = json.loads(json.dumps(RAWS["study-sensing-vs-comm.toml"]))
    _get(raw["sweep"], table)[key] = value
    path = tmp_path / "scenario.toml"
    path.write_text(to_toml(raw))
    code, _, err = run_cli(["sim", str(path), "--out", str(tmp_path / "out"), "--no-figure", *SHORT])
    assert code == 2
    assert_one_line(err, says)
    assert _FIELD.match(err.removeprefix("hetdat sim: ")), err


# --------------------------------------------------------------------------- a team too big for the machine
def team_file(path: Path, n: int, graph: str = 'kind = "complete"', agent: str = "") -> Path:
    """A scenario of ``n`` single integrators on ``graph``; ``agent``: the text of each (default: a valid one)."""
    body = agent or 'kind = "single"\nx0 = [0.0, 0.0]\nreference = { kind = "constant", value = [1.0, 1.0] }\n'
    head = f'name = "team"\n[run]\nT = 10.0\ndt = 1e-3\n\n[algorithm]\nid = 2\n\n[graph]\n{graph}\n\n'
    with open(path, "w") as fh:
        fh.write(head)
        for i in range(1, n + 1):
            fh.write(f"[[agents]]\nid = {i}\n{body}\n")
    return path


@pytest.fixture
def this_machine(monkeypatch: pytest.MonkeyPatch) -> None:
    """A machine like the one the budget's figures came from: 2 CPUs, 22 GiB available."""
    monkeypatch.setattr(budget, "cores", lambda: 2)
    monkeypatch.setattr(budget, "available_bytes", lambda: 22 * 2**30)


def test_200_agents_on_a_complete_graph_are_refused_before_any_process_starts(
    tmp_path: Path, this_machine: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    import sim.net.launch as launch_module

    path = team_file(tmp_path / "team.toml", 200)
    monkeypatch.setattr(launch_module, "prepare_run_folder", lambda *a: pytest.fail("a run folder was made"))
    out = tmp_path / "o"
    code, stdout, err = run_cli(["run", str(path), "--out", str(out)])
    assert code == 2 and stdout == "" and not out.exists()
    assert_one_line(err, "hetdat run: run: 200 agent processes take about 35 s to start on 2 CPU(s)", "--force")
    # Realtime, the message rate is the limit too: 39800 links at 1 kHz.
    team = budget.prescan(path, ["run.mode=realtime", "run.timeout_s=100"])
    assert team is not None and (team.n_agents, team.n_links) == (200, 39800)
    with pytest.raises(ScenarioError, match=r"39800 links at 1000 Hz are 3\.98e7 messages a second"):
        budget.check_team(team)
    budget.check_team(budget.prescan(ROOT / "examples" / "paper-filter.toml"))  # the examples are not refused


def test_a_million_agent_file_is_refused_without_parsing_it(
    tmp_path: Path, this_machine: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    import tomllib

    import sim.engine.command as sim_module
    import sim.net.launch as launch_module

    path = team_file(tmp_path / "million.toml", 10**6, 'kind = "ring"', agent='kind = "single"\n')
    for module in (launch_module, sim_module):
        monkeypatch.setattr(module, "load", lambda *a, **k: pytest.fail("the whole file was parsed"))
    # Nor parsed as TOML by any other way: only its head (what comes before the first [[agents]]) is.
    head = path.read_bytes().split(b"[[agents]]", 1)[0].decode()
    parsed: list[int] = []
    loads = tomllib.loads

    def counted_loads(text: str, **kw: object) -> dict:
        parsed.append(len(text))
        return loads(text, **kw)  # type: ignore[arg-type]

    def no_file_load(*a: object, **k: object) -> dict:
        pytest.fail("the whole file was parsed as TOML")

    monkeypatch.setattr(tomllib, "loads", counted_loads)
    monkeypatch.setattr(tomllib, "load", no_file_load)
    for command, needle in [
        ("run", "hetdat run: run: 1000000 agent processes need about 57.2 TiB of memory"),
        ("sim", "hetdat sim: run: 1000000 agents over 10001 samples need at least 373 GiB of memory"),
    ]:
        parsed.clear()
        code, stdout, err = run_cli([command, str(path), "--out", str(tmp_path / command)])
        assert parsed and max(parsed) <= len(head), parsed
        assert code == 2 and stdout == "", err
        assert_one_line(err, needle, "--force")
