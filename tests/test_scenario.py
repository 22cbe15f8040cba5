"""Scenario parsing (sim/scenario/): one-line errors naming the field, overrides, graphs, warnings, modes."""

from __future__ import annotations

import copy
import re
from pathlib import Path

import pytest

from sim.scenario.fields import ScenarioError
from sim.scenario.graph import generate_graph
from sim.scenario.model import (
    Scenario,
    from_dict,
    load,
)
from sim.scenario.overrides import apply_override
from sim.scenario.runconfig import RunConfig

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "examples" / "paper.toml"
PAPER_FILTER = ROOT / "examples" / "paper-filter.toml"

CONST = {"kind": "constant", "value": [1.0, 2.0]}
SINE = {"kind": "sinusoid", "amplitude": [1.0, 1.0], "omega": [1.0, 2.0]}


def base() -> dict:
    """A small valid scenario: a single, a double and an EL point mass on the path 1 - 2 - 3."""
    return {
        "name": "t",
        "run": {"T": 1.0, "dt": 1e-3},
        "algorithm": {"id": 1, "mode": "paper", "beta": 50.0, "alpha": 15.0},
        "graph": {"edges": [[1, 2], [2, 3]]},
        "agents": [
            {"id": 1, "kind": "single", "x0": [0.0, 0.0], "reference": dict(CONST)},
            {"id": 2, "kind": "double", "x0": [1.0, 0.0], "reference": dict(SINE)},
            {
                "id": 3,
                "kind": "euler-lagrange",
                "x0": [0.0, 1.0],
                "plant": {"model": "point-mass", "m": 1.0, "c": 0.5},
                "reference": dict(SINE),
            },
        ],
    }


def with_(**paths):
    """Return base() with dotted-path edits, e.g. with_(**{"run.dt": 0.0}); value DELETE removes the key."""
    raw = base()
    for path, value in paths.items():
        node = raw
        parts = path.split(".")
        for part in parts[:-1]:
            node = node[int(part)] if isinstance(node, list) else node[part]
        last = parts[-1]
        if value is DELETE:
            del node[last]
        elif isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value
    return raw


DELETE = object()


def error_of(raw) -> str:
    with pytest.raises(ScenarioError) as info:
        from_dict(raw)
    msg = str(info.value)
    assert "\n" not in msg, f"message is not one line: {msg!r}"
    assert msg.strip() == msg and msg
    return msg


def test_base_is_valid():
    scn = from_dict(base())
    assert isinstance(scn, Scenario)
    assert scn.ids == (1, 2, 3)
    assert scn.edges == ((1, 2), (2, 3))
    assert scn.dim == 2
    assert [a.neighbours for a in scn.agents] == [(2,), (1, 3), (2,)]
    assert scn.warnings == ()


# (edit, substrings the message must contain)
BAD_CASES = {
    "unknown top-level key": ({"colour": "red"}, ["scenario", "'colour'"]),
    "unknown run key": ({"run.dtt": 1e-3}, ["run", "'dtt'"]),
    "unknown algorithm key": ({"algorithm.betta": 3.0}, ["algorithm", "'betta'"]),
    "unknown agent key": ({"agents.0.mass": 1.0}, ["agents.1", "'mass'"]),
    "unknown plant key": ({"agents.2.plant.k": 1.0}, ["agents.3.plant", "'k'"]),
    "unknown reference key": ({"agents.1.reference.freq": 1.0}, ["agents.2.reference", "'freq'"]),
    "unknown graph key": ({"graph.weights": [1, 2]}, ["graph", "'weights'"]),
    "string for run.dt": ({"run.dt": "1e-3"}, ["run.dt", "number"]),
    "bool for run.T": ({"run.T": True}, ["run.T", "number"]),
    "bool for a gain": ({"algorithm.beta": True}, ["algorithm.beta"]),
    "bool for an x0 entry": ({"agents.0.x0": [True, 0.0]}, ["agents.1.x0[0]"]),
    "nan for a gain": ({"algorithm.alpha": float("nan")}, ["algorithm.alpha", "finite"]),
    "disconnected graph": ({"graph.edges": [[1, 2]]}, ["graph", "disconnected", "Assumption 1", "3"]),
    "edge to a missing agent": ({"graph.edges": [[1, 2], [2, 7]]}, ["graph.edges[1]", "7"]),
    "self-loop": ({"graph.edges": [[1, 2], [2, 3], [3, 3]]}, ["graph.edges[2]", "self-loop"]),
    "edge listed twice": ({"graph.edges": [[1, 2], [2, 3], [2, 1]]}, ["graph.edges", "twice"]),
    "malformed edge": ({"graph.edges": [[1, 2, 3]]}, ["graph.edges[0]"]),
    "graph missing": ({"graph": DELETE}, ["graph", "missing"]),
    "edges and kind": ({"graph.kind": "ring"}, ["graph", "edges", "kind"]),
    "unknown graph kind": ({"graph": {"kind": "torus"}}, ["graph.kind", "torus"]),
    "graph.n mismatch": ({"graph": {"kind": "ring", "n": 5}}, ["graph.n", "5"]),
    "mean degree out of range": ({"graph": {"kind": "random", "mean_degree": 9.0}}, ["graph.mean_degree"]),
    "duplicate ids": ({"agents.2.id": 2}, ["agents[2].id", "duplicate", "2"]),
    "missing id": ({"agents.0.id": DELETE}, ["agents[0].id", "missing"]),
    "dt zero": ({"run.dt": 0.0}, ["run.dt", "> 0"]),
    "dt negative": ({"run.dt": -1e-3}, ["run.dt", "> 0"]),
    "dt longer than T": ({"run.dt": 2.0}, ["run.dt", "run.T"]),
    "T zero": ({"run.T": 0.0}, ["run.T"]),
    "x0 dims differ": ({"agents.1.x0": [1.0, 0.0, 0.0]}, ["agents.2.x0", "3", "2"]),
    "v0 dims differ": ({"agents.1.v0": [1.0]}, ["agents.2.v0"]),
    "reference dims differ": (
        {"agents.0.reference": {"kind": "constant", "value": [1.0, 2.0, 3.0]}},
        ["agents.1.reference", "3"],
    ),
    "reference internally inconsistent": (
        {"agents.1.reference": {"kind": "sinusoid", "amplitude": [1.0, 1.0], "omega": [1.0]}},
        ["agents.2.reference"],
    ),
    "euler-lagrange without plant": ({"agents.2.plant": DELETE}, ["agents.3.plant", "euler-lagrange"]),
    "plant on a single": ({"agents.0.plant": {"model": "point-mass", "m": 1.0}}, ["agents.1.plant", "single"]),
    "theta_hat0 on a double": ({"agents.1.theta_hat0": [0.0, 0.0]}, ["agents.2.theta_hat0"]),
    "theta_hat0 wrong length": ({"agents.2.theta_hat0": [0.0, 0.0, 0.0]}, ["agents.3.theta_hat0", "2"]),
    "unknown plant model": ({"agents.2.plant": {"model": "wheel"}}, ["agents.3.plant.model", "wheel"]),
    "non-positive mass": ({"agents.2.plant.m": 0.0}, ["agents.3.plant.m"]),
    "arm in 3-D": (
        {
            "agents.0.x0": [0.0, 0.0, 0.0],
            "agents.0.reference": {"kind": "constant", "value": [0.0, 0.0, 0.0]},
            "agents.1.x0": [0.0, 0.0, 0.0],
            "agents.1.reference": {"kind": "constant", "value": [0.0, 0.0, 0.0]},
            "agents.2.x0": [0.0, 0.0, 0.0],
            "agents.2.reference": {"kind": "constant", "value": [0.0, 0.0, 0.0]},
            "agents.2.plant": {"model": "two-link-arm"},
            "agents.2.theta_hat0": [0.0] * 5,
        },
        ["agents.3.plant", "two-link-arm"],
    ),
    "v0 on a single": ({"agents.0.v0": [1.0, 0.0]}, ["agents.1.v0", "single"]),
    "missing x0": ({"agents.0.x0": DELETE}, ["agents.1.x0", "missing"]),
    "missing reference": ({"agents.0.reference": DELETE}, ["agents.1.reference", "missing"]),
    "unknown reference kind": ({"agents.0.reference": {"kind": "chirp"}}, ["agents.1.reference.kind", "chirp"]),
    "bad kind": ({"agents.0.kind": "triple"}, ["agents.1.kind", "triple"]),
    "no agents": ({"agents": []}, ["agents"]),
    "bad algorithm id": ({"algorithm.id": 3}, ["algorithm.id", "3"]),
    "string algorithm id": ({"algorithm.id": "1"}, ["algorithm.id", "integer"]),
    "bad mode": ({"algorithm.mode": "fast"}, ["algorithm.mode", "fast", "paper", "robust"]),
    "bad sign": ({"algorithm.sign": "tanh"}, ["algorithm.sign", "tanh", "sgn", "sat"]),
    "bad coupling": ({"algorithm.coupling": "both"}, ["algorithm.coupling", "both", "node", "edge"]),
    "eps zero": ({"algorithm.eps": 0.0}, ["algorithm.eps", "> 0"]),
    "eps negative": ({"algorithm.eps": -0.1}, ["algorithm.eps", "> 0"]),
    "eps a word": ({"algorithm.eps": "wide"}, ["algorithm.eps", "auto"]),
    "tail_from negative": ({"run.tail_from": -1.0}, ["run.tail_from", "[0, T]"]),
    "tail_from beyond T": ({"run.tail_from": 2.0}, ["run.tail_from", "[0, T]"]),
    "bad run mode": ({"run.mode": "fast"}, ["run.mode", "lockstep"]),
    "sample_dt below dt": ({"run.sample_dt": 1e-4}, ["run.sample_dt", "run.dt"]),
    "run not a table": ({"run": 3}, ["run", "table"]),
    "network not a table": ({"network": [1]}, ["network", "table"]),
    "empty name": ({"name": ""}, ["name"]),
}


@pytest.mark.parametrize("case", list(BAD_CASES))
def test_bad_input_is_one_line_naming_the_field(case):
    edits, needles = BAD_CASES[case]
    raw = with_(**edits)
    msg = error_of(raw)
    for needle in needles:
        assert needle in msg, f"{case}: {needle!r} not in {msg!r}"


def test_scenario_error_is_a_value_error():
    assert issubclass(ScenarioError, ValueError)


# --------------------------------------------------------------------------- files and overrides
def test_load_the_paper_examples():
    scn = load(PAPER)
    assert scn.name == "paper-example" and scn.algorithm == 1
    assert [a.kind for a in scn.agents] == ["single"] * 2 + ["double"] * 2 + ["euler-lagrange"] * 2
    assert scn.edges == ((1, 2), (1, 6), (2, 3), (3, 4), (4, 5), (5, 6))
    assert scn.agent(5).plant.m == 1.0 and scn.agent(6).plant.c == 0.6
    assert scn.agent(1).neighbours == (2, 6)
    assert scn.run == RunConfig(T=100.0, dt=1e-3, tail_from=60.0, seed=0)
    assert scn.run.n_steps == 100_000 and scn.run.sample_every == 100
    filt = load(PAPER_FILTER)
    assert filt.algorithm == 2 and filt.mode == "robust"


def test_agent_lookup_error_names_the_ids():
    with pytest.raises(ScenarioError, match=r"--id.*\[1, 2, 3, 4, 5, 6\]"):
        load(PAPER).agent(9)


def test_load_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ScenarioError, match="cannot read") as info:
        load(tmp_path / "nope.toml")
    assert "\n" not in str(info.value)
    bad = tmp_path / "bad.toml"
    bad.write_text("[run\nT = 1\n")
    with pytest.raises(ScenarioError, match="not valid TOML") as info:
        load(bad)
    assert "\n" not in str(info.value)


def test_load_small_file_from_tmp_path(tmp_path):
    f = tmp_path / "two.toml"
    f.write_text(
        "[run]\nT = 2.0\ndt = 0.01\n"
        '[graph]\nkind = "path"\n'
        '[[agents]]\nid = 10\nkind = "single"\nx0 = [0.0]\nreference = { kind = "ramp", slope = [1.0] }\n'
        '[[agents]]\nid = 20\nkind = "double"\nx0 = [1]\nreference = { kind = "constant", value = [2] }\n'
    )
    scn = load(f)
    assert scn.name == "two"  # the file's stem
    assert scn.edges == ((10, 20),)
    assert scn.run.tail_from == pytest.approx(1.2)  # default min(60, 0.6 T)
    assert any("ramp" in w and "Assumption 2" in w for w in scn.warnings)


def test_unknown_key_in_a_file(tmp_path):
    text = PAPER.read_text().replace("seed = 0\n", "seed = 0\nsteps = 10\n", 1)
    f = tmp_path / "x.toml"
    f.write_text(text)
    with pytest.raises(ScenarioError, match=r"^run: unknown key 'steps'") as info:
        load(f)
    assert "\n" not in str(info.value)


def test_override_run_dt():
    scn = load(PAPER, ["run.dt=2e-4"])
    assert scn.run.dt == 2e-4


def test_override_bare_word_is_a_string():
    scn = load(PAPER, ["algorithm.mode=robust"])
    assert scn.mode == "robust" and scn.options.sign == "sat"


def test_override_agent_by_id():
    scn = load(PAPER, ["agents.5.beta=30"])
    assert scn.agent(5).gains.beta == 30.0
    assert all(scn.agent(i).gains.beta == 25.0 for i in (1, 2, 3, 4, 6))


def test_override_nested_and_new_tables():
    raw = base()
    apply_override(raw, "agents.3.plant.m=2.5")
    apply_override(raw, "network.comm.loss.p = 0.1")
    apply_override(raw, 'name="renamed"')
    assert raw["agents"][2]["plant"]["m"] == 2.5
    assert raw["network"] == {"comm": {"loss": {"p": 0.1}}}
    scn = from_dict(raw)
    assert scn.agent(3).plant.m == 2.5 and scn.name == "renamed"


@pytest.mark.parametrize(
    ("item", "needles"),
    [
        ("foo", ["--set", "'foo'", "key=value"]),
        ("=3", ["--set", "empty"]),
        ("run..dt=1", ["--set", "empty"]),
        ("agents.9.beta=1", ["--set", "no agent with id 9"]),
        ("agents.x.beta=1", ["--set", "numeric id"]),
        ("run.dt.x=1", ["--set", "'dt'", "not a table"]),
    ],
)
def test_malformed_overrides(item, needles):
    with pytest.raises(ScenarioError) as info:
        load(PAPER, [item])
    msg = str(info.value)
    assert "\n" not in msg
    for needle in needles:
        assert needle in msg, (needle, msg)


def test_override_with_a_bad_value_names_the_field():
    with pytest.raises(ScenarioError, match=r"^run\.dt: expected a number, got 'fast'$"):
        load(PAPER, ["run.dt=fast"])


# --------------------------------------------------------------------------- graphs
def _connected(n, edges):
    nb = {i: set() for i in range(n)}
    for u, v in edges:
        nb[u].add(v)
        nb[v].add(u)
    seen, stack = {0}, [0]
    while stack:
        for j in nb[stack.pop()] - seen:
            seen.add(j)
            stack.append(j)
    return len(seen) == n


def test_fixed_generators():
    assert generate_graph("ring", 4) == [(0, 1), (1, 2), (2, 3), (3, 0)]
    assert generate_graph("ring", 2) == [(0, 1)]
    assert generate_graph("ring", 1) == []
    assert generate_graph("path", 4) == [(0, 1), (1, 2), (2, 3)]
    assert generate_graph("star", 4) == [(0, 1), (0, 2), (0, 3)]
    assert generate_graph("complete", 4) == [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    for kind in ("ring", "path", "star", "complete"):
        for n in (2, 3, 7):
            assert _connected(n, generate_graph(kind, n)), (kind, n)


@pytest.mark.parametrize("n", [2, 3, 10, 40])
@pytest.mark.parametrize("mean_degree", [0.0, 1.0, 2.5, 4.0])
def test_random_graph_is_connected_simple_and_has_the_target_size(n, mean_degree):
    md = min(mean_degree, n - 1)
    for seed in range(5):
        edges = generate_graph("random", n, md, seed)
        assert _connected(n, edges)
        assert all(0 <= u < v < n for u, v in edges)
        assert len(set(edges)) == len(edges)
        assert len(edges) == max(n - 1, round(md * n / 2))


def test_random_graph_is_reproducible_by_seed():
    assert generate_graph("random", 20, 4.0, 11) == generate_graph("random", 20, 4.0, 11)
    assert len({tuple(generate_graph("random", 20, 4.0, s)) for s in range(5)}) > 1


def test_generator_errors_name_the_field():
    with pytest.raises(ScenarioError, match=r"^graph\.kind"):
        generate_graph("torus", 4)
    with pytest.raises(ScenarioError, match=r"^graph\.n"):
        generate_graph("ring", 0)
    with pytest.raises(ScenarioError, match=r"^graph\.mean_degree"):
        generate_graph("random", 4, 3.5)


def test_generated_graph_in_a_scenario_maps_to_sorted_ids():
    raw = base()
    for agent, new in zip(raw["agents"], (30, 10, 20), strict=True):
        agent["id"] = new
    raw["graph"] = {"kind": "star"}
    scn = from_dict(raw)
    assert scn.edges == ((10, 20), (10, 30))  # star centred on the smallest id
    raw["graph"] = {"kind": "random", "mean_degree": 2.0, "seed": 5}
    a, b = from_dict(raw), from_dict(copy.deepcopy(raw))
    assert a.edges == b.edges
    raw["graph"] = {"kind": "random", "mean_degree": 2.0}
    raw["run"]["seed"] = 5
    assert from_dict(raw).edges == a.edges  # graph.seed defaults to run.seed


def test_random_graph_default_mean_degree_fits_a_small_team():
    # BUG (sim/scenario/graph.py, parse_graph: mean_degree = _num(g.get("mean_degree", 4.0), ...)): with no
    # mean_degree given, the default 4.0 is passed to generate_graph, which rejects it for any team of
    # <= 4 agents ("graph.mean_degree: must lie in [0, n - 1] = [0, 2], got 4.0" for a value the user
    # never wrote). A default must be valid: e.g. min(4, n - 1), which for 3 agents is the triangle.
    raw = base()
    raw["graph"] = {"kind": "random"}
    scn = from_dict(raw)
    assert 2 <= len(scn.edges) <= 3
    assert all(a.neighbours for a in scn.agents)


def test_set_graph_kind_as_advertised_by_the_cli_help():
    # BUG (sim/cli.py _EPILOG advertises "--set graph.kind=ring"; sim/scenario/graph.py parse_graph rejects it):
    # both example files give graph.edges, so this documented override always fails with
    # "graph: give either edges = [...] or kind = ..., not both", and --set cannot delete keys, so
    # there is no way at all to put an example on a generated graph. Expected: a --set graph.kind
    # replaces the file's explicit edges (or the help must stop advertising it).
    scn = load(PAPER, ["graph.kind=ring"])
    assert scn.edges == ((1, 2), (1, 6), (2, 3), (3, 4), (4, 5), (5, 6))
    scn = load(PAPER, ["graph.kind=complete"])
    assert len(scn.edges) == 15


def test_single_agent_needs_no_graph():
    raw = base()
    raw["agents"] = raw["agents"][:1]
    del raw["graph"]
    scn = from_dict(raw)
    assert scn.edges == () and scn.agents[0].neighbours == ()


# --------------------------------------------------------------------------- warnings
def test_paper_beta_triggers_theorem1_warning():
    scn = load(PAPER)
    th1 = [w for w in scn.warnings if "Theorem 1" in w]
    assert len(th1) == 1 and "25" in th1[0]
    assert all("\n" not in w for w in scn.warnings)
    # beta = 40 exceeds r_bar + vr_bar (26 + 2.72 for r_6) and clears it
    assert not [w for w in load(PAPER, ["algorithm.beta=40"]).warnings if "Theorem 1" in w]


def test_one_agents_small_beta_triggers_theorem1_warning():
    scn = load(PAPER, ["algorithm.beta=40", "agents.3.beta=10"])
    assert [w for w in scn.warnings if "Theorem 1" in w]


def test_eta_not_above_kappa_triggers_theorem2_warning():
    assert not [w for w in load(PAPER_FILTER).warnings if "Theorem 2" in w]
    scn = load(PAPER_FILTER, ["algorithm.eta=2.0"])  # eta = kappa = 2
    th2 = [w for w in scn.warnings if "Theorem 2" in w]
    assert len(th2) == 1 and "eta" in th2[0] and "kappa" in th2[0]
    scn = load(PAPER_FILTER, ["agents.4.eta=1.5"])
    assert [w for w in scn.warnings if "Theorem 2" in w and "eta" in w]
    scn = load(PAPER_FILTER, ["algorithm.kappa=1.0"])
    assert [w for w in scn.warnings if "kappa > 1" in w]


def test_warnings_are_not_errors():
    scn = load(PAPER_FILTER, ["algorithm.eta=0.5", "algorithm.kappa=0.5", "algorithm.gamma=0.0"])
    assert len([w for w in scn.warnings if "Theorem 2" in w]) >= 2


# --------------------------------------------------------------------------- modes
def test_paper_mode_resolves_sgn_and_node():
    scn = load(PAPER)
    assert scn.mode == "paper"
    assert scn.options.sign == "sgn" and scn.options.coupling == "node"
    assert scn.options.eps_auto is False
    assert all(a.options == scn.options for a in scn.agents)
    assert scn.agents[0].options.switch.kind == "sgn"


@pytest.mark.parametrize("path", [PAPER, PAPER_FILTER])
def test_robust_mode_resolves_sat_edge_and_auto_eps(path):
    scn = load(path, ["algorithm.mode=robust"])
    assert scn.mode == "robust"
    assert scn.options.sign == "sat" and scn.options.coupling == "edge"
    assert scn.options.eps_auto is True
    assert scn.options.eps > 0
    assert scn.agents[0].options.switch.kind == "sat"
    assert scn.agents[0].options.switch.eps == scn.options.eps
    # the width is the algorithm's, so a smaller step keeps it (it was narrower before)
    finer = load(path, ["algorithm.mode=robust", "run.dt=2e-4"])
    assert finer.options.eps == scn.options.eps


def test_explicit_options_override_the_named_mode():
    scn = load(PAPER, ["algorithm.mode=robust", "algorithm.eps=0.5"])
    assert scn.mode == "custom" and scn.options.eps == 0.5 and scn.options.eps_auto is False
    scn = load(PAPER, ["algorithm.mode=robust", "algorithm.sign=sgn"])
    assert scn.mode == "custom" and scn.options.sign == "sgn" and scn.options.eps_auto is False
    scn = load(PAPER_FILTER, ["algorithm.mode=paper", "algorithm.coupling=edge"])
    assert scn.mode == "custom" and scn.options.sign == "sgn" and scn.options.coupling == "edge"
    scn = load(PAPER_FILTER, ["algorithm.mode=paper"])
    assert scn.mode == "paper" and scn.options.coupling == "node"
    scn = load(PAPER_FILTER, ['algorithm.eps="auto"'])
    assert scn.mode == "robust" and scn.options.eps_auto is True


# --------------------------------------------------------------------------- CLI contract
def test_cli_bad_scenario_exits_2_with_one_line(tmp_path, capsys):
    from sim.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text(PAPER.read_text().replace("dt = 1e-3", 'dt = "fast"', 1))
    assert main(["sim", str(bad), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.endswith("\n")
    assert "run.dt" in err and err.startswith("hetdat sim: ")
    assert not (tmp_path / "out").exists()


def test_cli_malformed_set_exits_2_with_one_line(tmp_path, capsys):
    from sim.cli import main

    assert main(["sim", str(PAPER), "--set", "foo", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--set" in err


def test_two_link_arms_must_share_gravity() -> None:
    from sim.scenario.model import from_dict as _from_dict

    arm = {"model": "two-link-arm", "g0": 9.81}
    raw = {
        "graph": {"edges": [[1, 2]]},
        "agents": [
            {
                "id": 1,
                "kind": "euler-lagrange",
                "x0": [0.0, 0.0],
                "plant": dict(arm),
                "reference": {"kind": "constant", "value": [0.0, 0.0]},
            },
            {
                "id": 2,
                "kind": "euler-lagrange",
                "x0": [0.0, 0.0],
                "plant": dict(arm, g0=1.62),
                "reference": {"kind": "constant", "value": [0.0, 0.0]},
            },
        ],
    }
    with pytest.raises(ScenarioError, match=r"agents\.2\.plant\.g0: 1\.62 differs from agents\.1\.plant\.g0"):
        _from_dict(raw)


@pytest.mark.parametrize(
    "item,field",
    [
        ("run.seed=-1", "run.seed"),
        ("run.seed=9223372036854775807", None),
        ("agents.1.reference.amplitude=[1e300, 1.0]", "agents.1.reference.amplitude[0]"),
        ("agents.1.reference.omega=[1e13, 1.0]", "agents.1.reference.omega[0]"),
    ],
)
def test_seeds_and_reference_sizes_that_would_overflow_are_refused(item, field):
    if field is None:
        assert load(PAPER, [item]).run.seed == 2**63 - 1
        return
    with pytest.raises(ScenarioError, match=rf"^{re.escape(field)}: "):
        load(PAPER, [item])
