"""The [network] table and the per-agent timing keys (sim/scenario/): validation, resolution, --set, warnings."""

from __future__ import annotations

import copy
import math
from dataclasses import MISSING, fields
from pathlib import Path

import pytest

from agents.channel.models import DELAY_KINDS, IDEAL, LOSS_KINDS, ChannelModel, Delay, Link, Loss
from agents.model.spec import AgentSpec
from sim.scenario import network as N
from sim.scenario.agents import TIMING_KEYS
from sim.scenario.fields import ScenarioError
from sim.scenario.model import from_dict, load
from sim.scenario.network import LinkOverride, NetworkConfig
from sim.scenario.overrides import apply_override
from sim.scenario.warnings import delay_steps

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "examples" / "paper.toml"
PAPER_FILTER = ROOT / "examples" / "paper-filter.toml"
IMPAIRED = ROOT / "examples" / "impaired.toml"

CONST = {"kind": "constant", "value": [1.0, 2.0]}


def base(algorithm: int = 2) -> dict:
    """Four single integrators on the ring 1-2-3-4-1 (neighbours: 1: 2, 4; 2: 1, 3; 3: 2, 4; 4: 1, 3)."""
    return {
        "name": "net",
        "run": {"T": 1.0, "dt": 1e-3},
        "algorithm": {"id": algorithm, "mode": "robust"},
        "graph": {"edges": [[1, 2], [2, 3], [3, 4], [4, 1]]},
        "agents": [{"id": i, "kind": "single", "x0": [0.0, 0.0], "reference": dict(CONST)} for i in (1, 2, 3, 4)],
    }


def with_network(net: dict, algorithm: int = 2) -> dict:
    raw = base(algorithm)
    raw["network"] = copy.deepcopy(net)
    return raw


def error_of(raw: dict, base_dir: Path | None = None) -> str:
    with pytest.raises(ScenarioError) as info:
        from_dict(raw, base_dir=base_dir)
    msg = str(info.value)
    assert "\n" not in msg, f"message is not one line: {msg!r}"
    assert msg.strip() == msg and msg
    return msg


def link(scn, src: int, dst: int) -> Link:
    (lk,) = [lk for lk in scn.links() if (lk.src, lk.dst) == (src, dst)]
    return lk


# --------------------------------------------------------------------------- errors
COMM = "network.comm"
# (network table, substrings the message must contain, in order where it matters)
BAD_NETWORK = {
    "unknown network key": ({"loss": 0.1}, ["network: unknown key 'loss'", "sensing, comm, links"]),
    "network.agents is not a thing": ({"agents": {"period": 2}}, ["network: unknown key 'agents'"]),
    "channel not a table": ({"comm": 3}, ["network.comm", "table"]),
    "unknown comm key": (
        {"comm": {"jitter": 0.1}},
        ["network.comm: unknown key 'jitter'", "delay, loss, every, duplicate, reorder, stale_after, every_s"],
    ),
    "noise on comm": (
        {"comm": {"noise": {"std": 0.1}}},
        ["network.comm: unknown key 'noise' on the comm channel", "allowed: delay, loss, every", "network.sensing"],
    ),
    "every on comm zero": ({"comm": {"every": 0}}, ["network.comm.every: must be >= 1 step", "got 0"]),
    "duplicate on sensing": (
        {"sensing": {"duplicate": 0.1}},
        [
            "network.sensing: unknown key 'duplicate' on the sensing channel",
            "allowed: delay, loss, noise, every, stale_after",
            "network.comm",
        ],
    ),
    "reorder on sensing": ({"sensing": {"reorder": True}}, ["network.sensing: unknown key 'reorder'", "network.comm"]),
    "delay not a table": ({"comm": {"delay": 0.02}}, ["network.comm.delay: expected a table", "0.02"]),
    "unknown delay kind": (
        {"comm": {"delay": {"kind": "gamma"}}},
        ["network.comm.delay.kind: got 'gamma'", "constant, uniform, normal, pareto, empirical"],
    ),
    "key of another delay kind": (
        {"comm": {"delay": {"kind": "constant", "mean": 0.1}}},
        ["network.comm.delay: unknown key 'mean'", "kind, value"],
    ),
    "kind defaults to constant": ({"comm": {"delay": {"mean": 0.1}}}, ["network.comm.delay: unknown key 'mean'"]),
    "negative constant delay": (
        {"comm": {"delay": {"kind": "constant", "value": -0.1}}},
        ["network.comm.delay.value: must be >= 0 seconds, got -0.1"],
    ),
    "string delay": (
        {"comm": {"delay": {"value": "fast"}}},
        ["network.comm.delay.value: expected a number, got 'fast'"],
    ),
    "uniform low above high": (
        {"comm": {"delay": {"kind": "uniform", "low": 0.2, "high": 0.1}}},
        ["network.comm.delay.high: must be >= low = 0.2, got 0.1"],
    ),
    "uniform negative low": (
        {"comm": {"delay": {"kind": "uniform", "low": -0.1, "high": 0.1}}},
        ["network.comm.delay.low: must be >= 0"],
    ),
    "normal negative std": (
        {"comm": {"delay": {"kind": "normal", "mean": 0.02, "std": -0.01}}},
        ["network.comm.delay.std: must be >= 0", "-0.01"],
    ),
    "normal negative mean": (
        {"comm": {"delay": {"kind": "normal", "mean": -0.02}}},
        ["network.comm.delay.mean: must be >= 0"],
    ),
    "pareto shape zero": (
        {"comm": {"delay": {"kind": "pareto", "scale": 0.01, "shape": 0.0}}},
        ["network.comm.delay.shape: must be > 0, got 0.0"],
    ),
    "pareto cap zero": (
        {"comm": {"delay": {"kind": "pareto", "scale": 0.01, "shape": 2.0, "cap": 0.0}}},
        ["network.comm.delay.cap: must be > 0"],
    ),
    "pareto negative scale": (
        {"comm": {"delay": {"kind": "pareto", "scale": -0.01, "shape": 2.0}}},
        ["network.comm.delay.scale: must be >= 0"],
    ),
    "empirical without samples": (
        {"comm": {"delay": {"kind": "empirical"}}},
        ["network.comm.delay: an empirical delay needs samples", "file"],
    ),
    "empirical with both": (
        {"comm": {"delay": {"kind": "empirical", "samples": [0.1], "file": "d.csv"}}},
        ["network.comm.delay", "not both"],
    ),
    "empirical empty samples": (
        {"comm": {"delay": {"kind": "empirical", "samples": []}}},
        ["network.comm.delay.samples: expected a non-empty list"],
    ),
    "empirical negative sample": (
        {"comm": {"delay": {"kind": "empirical", "samples": [0.1, -0.2]}}},
        ["network.comm.delay.samples[1]: a delay must be >= 0 seconds, got -0.2"],
    ),
    "empirical nan sample": (
        {"comm": {"delay": {"kind": "empirical", "samples": [float("nan")]}}},
        ["network.comm.delay.samples[0]: expected a finite number"],
    ),
    "empirical file not a string": (
        {"comm": {"delay": {"kind": "empirical", "file": 3}}},
        ["network.comm.delay.file: expected a path", "3"],
    ),
    "loss p above 1": (
        {"comm": {"loss": {"kind": "bernoulli", "p": 1.5}}},
        ["network.comm.loss.p: must lie in [0, 1], got 1.5"],
    ),
    "loss p negative": ({"comm": {"loss": {"p": -0.1}}}, ["network.comm.loss.p: must lie in [0, 1], got -0.1"]),
    "ge r out of range": (
        {"comm": {"loss": {"kind": "gilbert-elliott", "p": 0.1, "r": 2.0}}},
        ["network.comm.loss.r: must lie in [0, 1], got 2.0"],
    ),
    "ge loss_bad out of range": (
        {"comm": {"loss": {"kind": "gilbert-elliott", "loss_bad": 1.1}}},
        ["network.comm.loss.loss_bad: must lie in [0, 1]"],
    ),
    "bernoulli has no r": (
        {"comm": {"loss": {"kind": "bernoulli", "r": 0.5}}},
        ["network.comm.loss: unknown key 'r'", "kind, p"],
    ),
    "unknown loss kind": (
        {"comm": {"loss": {"kind": "burst"}}},
        ["network.comm.loss.kind: got 'burst'", "gilbert-elliott"],
    ),
    "loss probability a bool": ({"comm": {"loss": {"p": True}}}, ["network.comm.loss.p: expected a probability"]),
    "noise negative": ({"sensing": {"noise": {"std": -1.0}}}, ["network.sensing.noise.std: must be >= 0, got -1.0"]),
    "noise kind": (
        {"sensing": {"noise": {"kind": "laplace"}}},
        ["network.sensing.noise.kind: got 'laplace'", "gaussian"],
    ),
    "noise not a table": ({"sensing": {"noise": 0.05}}, ["network.sensing.noise: expected a table", "gaussian"]),
    "every zero": ({"sensing": {"every": 0}}, ["network.sensing.every: must be >= 1 step", "got 0"]),
    "every a float": ({"sensing": {"every": 2.5}}, ["network.sensing.every: expected an integer, got 2.5"]),
    "every a bool": ({"sensing": {"every": True}}, ["network.sensing.every: expected an integer"]),
    "duplicate above 1": ({"comm": {"duplicate": 2.0}}, ["network.comm.duplicate: must lie in [0, 1], got 2.0"]),
    "reorder a string": ({"comm": {"reorder": "yes"}}, ["network.comm.reorder: expected true or false, got 'yes'"]),
    "stale_after zero": ({"comm": {"stale_after": 0.0}}, ["network.comm.stale_after: must be > 0 seconds", "0.0"]),
    "stale_after negative on sensing": ({"sensing": {"stale_after": -1}}, ["network.sensing.stale_after: must be > 0"]),
    "stale_after a word": (
        {"comm": {"stale_after": "never"}},
        ["network.comm.stale_after: expected seconds > 0 or inf"],
    ),
    "links not a list": ({"links": {"from": 1}}, ["network.links: expected [[network.links]] entries"]),
    "link not a table": ({"links": [3]}, ["network.links[0]: expected a table"]),
    "link without channel": (
        {"links": [{"from": 1, "to": 2}]},
        ["network.links[0].channel: got missing", "sensing, comm"],
    ),
    "link bad channel": (
        {"links": [{"from": 1, "to": 2, "channel": "radio"}]},
        ["network.links[0].channel: got 'radio'"],
    ),
    "link without from": ({"links": [{"to": 2, "channel": "comm"}]}, ["network.links[0].from: missing"]),
    "link without to": ({"links": [{"from": 1, "channel": "comm"}]}, ["network.links[0].to: missing"]),
    "link from a string": (
        {"links": [{"from": "1", "to": 2, "channel": "comm"}]},
        ["network.links[0].from: expected an integer"],
    ),
    "link to a missing agent": (
        {"links": [{"from": 1, "to": 9, "channel": "comm"}]},
        ["network.links[0].to: agent 9 does not exist", "[1, 2, 3, 4]"],
    ),
    "link not an edge": (
        {"links": [{"from": 1, "to": 3, "channel": "comm"}]},
        ["network.links[0]: [1, 3] is not an edge of the graph", "edges of agent 1: [1, 2], [1, 4]"],
    ),
    "link self-loop": ({"links": [{"from": 2, "to": 2, "channel": "comm"}]}, ["[2, 2] is not an edge"]),
    "link twice": (
        {"links": [{"from": 1, "to": 2, "channel": "comm"}, {"from": 1, "to": 2, "channel": "comm"}]},
        ["network.links[1]: the comm link 1 -> 2 is already overridden by network.links[0]"],
    ),
    "link key of the other channel": (
        {"links": [{"from": 1, "to": 2, "channel": "comm", "noise": {"std": 0.1}}]},
        ["network.links[0]: unknown key 'noise' on the comm channel", "from, to, channel, delay"],
    ),
    "link unknown key": (
        {"links": [{"from": 1, "to": 2, "channel": "sensing", "colour": "red"}]},
        ["network.links[0]: unknown key 'colour' on the sensing channel"],
    ),
    "link bad value": (
        {"links": [{"from": 1, "to": 2, "channel": "comm", "loss": {"p": 1.5}}]},
        ["network.links[0].loss.p: must lie in [0, 1], got 1.5"],
    ),
}


@pytest.mark.parametrize("case", list(BAD_NETWORK))
def test_bad_network_is_one_line_naming_the_field(case):
    net, needles = BAD_NETWORK[case]
    msg = error_of(with_network(net))
    for needle in needles:
        assert needle in msg, f"{case}: {needle!r} not in {msg!r}"


def test_network_not_a_table():
    raw = base()
    raw["network"] = [1]
    assert error_of(raw).startswith("network: expected a table")


# (agent key, value, substrings)
BAD_TIMING = [
    ("period", 0, ["agents.3.period: must be >= 1 step, got 0"]),
    ("period", -3, ["agents.3.period: must be >= 1 step, got -3"]),
    ("period", 1.5, ["agents.3.period: expected an integer, got 1.5"]),
    ("offset", -1, ["agents.3.offset: must be >= 0 steps, got -1"]),
    ("offset", "late", ["agents.3.offset: expected an integer"]),
    ("clock_skew", -1.0, ["agents.3.clock_skew: must be > -1", "got -1.0"]),
    ("clock_skew", "fast", ["agents.3.clock_skew: expected a number"]),
    ("jitter", -0.001, ["agents.3.jitter: must be >= 0 seconds, got -0.001"]),
    ("jitter", float("inf"), ["agents.3.jitter: expected a finite number"]),
]


@pytest.mark.parametrize(("key", "value", "needles"), BAD_TIMING)
def test_bad_timing_is_one_line_naming_the_field(key, value, needles):
    raw = base()
    raw["agents"][2][key] = value
    msg = error_of(raw)
    for needle in needles:
        assert needle in msg, (needle, msg)


def test_timing_keys_on_run_are_unknown():
    raw = base()
    raw["run"]["period"] = 2
    assert error_of(raw).startswith("run: unknown key 'period'")


# --------------------------------------------------------------------------- key lists come from the dataclasses
def test_key_lists_match_the_dataclass_fields():
    delay_params = {k for ks in N.DELAY_PARAMS.values() for k in ks} - {"file"}
    assert delay_params == {f.name for f in fields(Delay)} - {"kind"}
    assert set(N.DELAY_KIND_KEYS) == set(DELAY_KINDS)
    assert set(N.LOSS_KIND_KEYS["gilbert-elliott"]) == {f.name for f in fields(Loss)}
    assert set(N.LOSS_KIND_KEYS) == set(LOSS_KINDS)
    every_channel_key = set(N.CHANNEL_KEYS["sensing"]) | set(N.CHANNEL_KEYS["comm"])
    # noise_tau is the noise table's tau_s (an ou noise), not a channel key
    assert {N.MODEL_FIELD[k] for k in every_channel_key} == {f.name for f in fields(ChannelModel)} - {"noise_tau"}
    assert N.CHANNEL_KEYS["sensing"] == ("delay", "loss", "noise", "every", "stale_after", "every_s")
    assert N.CHANNEL_KEYS["comm"] == ("delay", "loss", "every", "duplicate", "reorder", "stale_after", "every_s")
    defaulted = [f.name for f in fields(AgentSpec) if f.default is not MISSING and f.name != "incoming"]
    assert list(TIMING_KEYS) == defaulted == ["period", "offset", "clock_skew", "jitter"]


# --------------------------------------------------------------------------- no [network]: today's run
@pytest.mark.parametrize("path", [PAPER, PAPER_FILTER])
def test_no_network_gives_ideal_links(path):
    scn = load(path)
    assert scn.network == NetworkConfig()
    assert scn.ideal_network
    channel = "sensing" if scn.algorithm == 1 else "comm"
    links = scn.links()
    assert len(links) == 2 * len(scn.edges)
    for a in scn.agents:
        assert tuple(lk.src for lk in a.incoming) == a.neighbours
        assert all(lk.dst == a.id and lk.channel == channel and lk.model == IDEAL and lk.ideal for lk in a.incoming)
        assert (a.period, a.offset, a.clock_skew, a.jitter) == (1, 0, 0.0, 0.0)
    # agents in file order, each agent's neighbours ascending
    assert [(lk.dst, lk.src) for lk in links] == [(a.id, j) for a in scn.agents for j in a.neighbours]
    assert not [w for w in scn.warnings if "network" in w or "lockstep" in w]


def test_links_carry_the_run_seed():
    raw = base()
    raw["run"]["seed"] = 17
    assert {lk.seed for lk in from_dict(raw).links()} == {17}


def test_an_empty_network_table_is_ideal():
    scn = from_dict(with_network({"sensing": {}, "comm": {}, "links": []}))
    assert scn.network == NetworkConfig() and scn.ideal_network and scn.warnings == ()


def test_default_valued_tables_are_ideal_and_do_not_warn():
    net = {"sensing": {"delay": {"kind": "constant", "value": 0.0}, "every": 1, "stale_after": float("inf")}}
    scn = from_dict(with_network(net))
    assert scn.network.sensing == IDEAL and scn.ideal_network and scn.warnings == ()


# --------------------------------------------------------------------------- resolution
def test_impaired_example_resolves_every_direction():
    scn = load(IMPAIRED)
    assert scn.name == "impaired" and scn.algorithm == 2 and scn.mode == "robust"
    comm = ChannelModel(
        delay=Delay(kind="normal", mean=0.02, std=0.005),
        loss=Loss(kind="gilbert-elliott", p=0.01, r=0.3, loss_bad=1.0, loss_good=0.0),
        stale_after=0.5,
    )
    assert scn.network.comm == comm
    assert scn.network.sensing == ChannelModel(noise_std=0.05, every=5)
    over = replace_loss(comm, Loss(kind="bernoulli", p=0.5))
    assert scn.network.overrides == (LinkOverride("comm", 3, 4, over, ("loss",)),)
    # which neighbours: the ring 1-2-3-4-5-6-1, each agent hearing both of its neighbours on comm
    assert {a.id: tuple(lk.src for lk in a.incoming) for a in scn.agents} == {
        1: (2, 6),
        2: (1, 3),
        3: (2, 4),
        4: (3, 5),
        5: (4, 6),
        6: (1, 5),
    }
    assert all(lk.channel == "comm" for lk in scn.links()) and len(scn.links()) == 12
    # the override applies to 3 -> 4 only; 4 -> 3 and every other direction keep the comm table
    assert link(scn, 3, 4).model == over
    assert link(scn, 3, 4).model.delay == comm.delay and link(scn, 3, 4).model.stale_after == 0.5
    assert link(scn, 4, 3).model == comm
    assert all(lk.model == comm for lk in scn.links() if (lk.src, lk.dst) != (3, 4))
    assert scn.network.model("comm", 3, 4) == over and scn.network.model("comm", 4, 3) == comm
    assert scn.network.model("sensing", 3, 4) == scn.network.sensing
    assert not scn.ideal_network


def replace_loss(model: ChannelModel, loss: Loss) -> ChannelModel:
    from dataclasses import replace

    return replace(model, loss=loss)


def test_impaired_example_under_algorithm_1_reads_the_sensing_table():
    scn = load(IMPAIRED, ["algorithm.id=1"])
    assert all(lk.channel == "sensing" and lk.model == ChannelModel(noise_std=0.05, every=5) for lk in scn.links())
    assert any(w.startswith("network.comm: set, but algorithm 1 reads the sensing channel") for w in scn.warnings)
    assert any(w.startswith("network.links[0]: on the comm channel, but algorithm 1") for w in scn.warnings)


def test_override_replaces_only_its_keys_on_its_direction():
    net = {
        "comm": {"delay": {"kind": "normal", "mean": 0.02, "std": 0.005}, "duplicate": 0.1, "stale_after": 0.5},
        "links": [
            {"from": 2, "to": 3, "channel": "comm", "delay": {"kind": "constant", "value": 0.1}, "reorder": True},
            {"from": 2, "to": 3, "channel": "sensing", "every": 4},
        ],
    }
    scn = from_dict(with_network(net))
    m = link(scn, 2, 3).model
    # a table is replaced whole: the constant delay does not inherit the normal's mean
    assert m.delay == Delay(kind="constant", value=0.1)
    assert m.reorder is True and m.duplicate == 0.1 and m.stale_after == 0.5
    assert link(scn, 3, 2).model == scn.network.comm
    assert scn.network.overrides[1].model == ChannelModel(every=4)
    assert "network.links[1]: on the sensing channel, but algorithm 2 reads the comm channel" in scn.warnings[0]


def test_every_delay_kind_resolves():
    kinds = {
        "constant": ({"value": 0.01}, Delay(kind="constant", value=0.01)),
        "uniform": ({"low": 0.01, "high": 0.03}, Delay(kind="uniform", low=0.01, high=0.03)),
        "normal": ({"mean": 0.02, "std": 0.0}, Delay(kind="normal", mean=0.02)),
        "pareto": ({"scale": 0.01, "shape": 1.5}, Delay(kind="pareto", scale=0.01, shape=1.5, cap=math.inf)),
        "empirical": ({"samples": [0, 0.01, 0.02]}, Delay(kind="empirical", samples=(0.0, 0.01, 0.02))),
    }
    for kind, (params, want) in kinds.items():
        scn = from_dict(with_network({"comm": {"delay": {"kind": kind, **params}}}))
        assert scn.network.comm.delay == want, kind
    scn = from_dict(with_network({"comm": {"delay": {"kind": "pareto", "scale": 0.01, "shape": 1.5, "cap": 0.5}}}))
    assert scn.network.comm.delay.cap == 0.5


def test_loss_parameters_default_to_the_dataclass():
    scn = from_dict(with_network({"comm": {"loss": {"kind": "gilbert-elliott", "p": 0.1, "r": 0.2}}}))
    assert scn.network.comm.loss == Loss(kind="gilbert-elliott", p=0.1, r=0.2, loss_bad=1.0, loss_good=0.0)
    scn = from_dict(with_network({"comm": {"loss": {"p": 0.25}}}))
    assert scn.network.comm.loss == Loss(kind="bernoulli", p=0.25)


def test_stale_after_inf_is_never():
    net = {"comm": {"stale_after": 0.5}, "links": [{"from": 1, "to": 2, "channel": "comm", "stale_after": math.inf}]}
    scn = from_dict(with_network(net))
    assert link(scn, 1, 2).model.stale_after == math.inf and link(scn, 2, 1).model.stale_after == 0.5


def test_agent_timing_resolves_and_reaches_the_links():
    raw = base()
    raw["run"]["mode"] = "realtime"
    raw["agents"][1].update(period=3, offset=2, clock_skew=-0.01, jitter=1e-4)  # agent 2
    scn = from_dict(raw)
    a2 = scn.agent(2)
    assert (a2.period, a2.offset, a2.clock_skew, a2.jitter) == (3, 2, -0.01, 1e-4)
    # the links out of agent 2 carry its schedule; the links into it carry its neighbours'
    assert (link(scn, 2, 1).src_period, link(scn, 2, 1).src_offset) == (3, 2)
    assert (link(scn, 2, 3).src_period, link(scn, 2, 3).src_offset) == (3, 2)
    assert (link(scn, 1, 2).src_period, link(scn, 1, 2).src_offset) == (1, 0)
    assert all(lk.model == IDEAL for lk in scn.links())
    assert not scn.ideal_network
    assert scn.warnings == ()  # realtime: skew and jitter apply


def test_a_period_alone_breaks_ideal_network_even_without_neighbours():
    raw = base()
    raw["agents"] = raw["agents"][:1]
    del raw["graph"]
    assert from_dict(raw).ideal_network
    raw["agents"][0]["period"] = 2
    scn = from_dict(raw)
    assert scn.links() == () and not scn.ideal_network


# --------------------------------------------------------------------------- empirical delays from a file
def _scenario_with_file(tmp_path: Path, file: str) -> Path:
    f = tmp_path / "scn.toml"
    text = PAPER_FILTER.read_text() + f'\n[network.comm]\ndelay = {{ kind = "empirical", file = "{file}" }}\n'
    f.write_text(text)
    return f


def test_empirical_file_is_relative_to_the_scenario_folder(tmp_path, monkeypatch):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "delays.csv").write_text("0.010\n0.020, 0.030\n\n0.5,\n")
    f = _scenario_with_file(tmp_path, "data/delays.csv")
    monkeypatch.chdir(ROOT)  # not the scenario's folder
    scn = load(f)
    assert scn.network.comm.delay == Delay(kind="empirical", samples=(0.01, 0.02, 0.03, 0.5))
    assert all(lk.model.delay.samples == (0.01, 0.02, 0.03, 0.5) for lk in scn.links())


def test_from_dict_takes_the_base_dir(tmp_path):
    (tmp_path / "d.txt").write_text("0.1\n")
    raw = with_network({"comm": {"delay": {"kind": "empirical", "file": "d.txt"}}})
    assert from_dict(raw, base_dir=tmp_path).network.comm.delay.samples == (0.1,)


@pytest.mark.parametrize(
    ("content", "needles"),
    [
        (None, ["network.comm.delay.file: cannot read", "delays.csv", "No such file"]),
        ("", ["network.comm.delay.file:", "delays.csv", "holds no delays"]),
        ("\n , \n", ["holds no delays"]),
        ("0.1\nabc\n", ["network.comm.delay.file:", "delays.csv", "line 2: 'abc' is not a number"]),
        ("0.1,-0.2\n", ["line 1: '-0.2'", "finite and >= 0"]),
        ("inf\n", ["line 1: 'inf'", "finite"]),
        (b"\xff\xfe\x00", ["network.comm.delay.file:", "not a text file"]),
    ],
)
def test_bad_empirical_file_is_one_line(tmp_path, content, needles):
    if isinstance(content, bytes):
        (tmp_path / "delays.csv").write_bytes(content)
    elif content is not None:
        (tmp_path / "delays.csv").write_text(content)
    f = _scenario_with_file(tmp_path, "delays.csv")
    with pytest.raises(ScenarioError) as info:
        load(f)
    msg = str(info.value)
    assert "\n" not in msg
    assert str(tmp_path / "delays.csv") in msg
    for needle in needles:
        assert needle in msg, (needle, msg)


def test_empirical_file_that_is_a_folder(tmp_path):
    (tmp_path / "delays.csv").mkdir()
    with pytest.raises(ScenarioError, match=r"^network\.comm\.delay\.file: cannot read .*delays\.csv") as info:
        load(_scenario_with_file(tmp_path, "delays.csv"))
    assert "\n" not in str(info.value)


# --------------------------------------------------------------------------- --set
def test_set_a_delay_parameter():
    scn = load(IMPAIRED, ["network.comm.delay.mean=0.03"])
    assert scn.network.comm.delay == Delay(kind="normal", mean=0.03, std=0.005)
    assert link(scn, 1, 2).model.delay.mean == 0.03


def test_set_creates_the_network_tables():
    scn = load(PAPER_FILTER, ["network.comm.delay.kind=constant", "network.comm.delay.value=0.05"])
    assert scn.network.comm == ChannelModel(delay=Delay(kind="constant", value=0.05))
    assert all(lk.model.delay.value == 0.05 for lk in scn.links()) and not scn.ideal_network
    scn = load(PAPER_FILTER, ["network.comm.delay.kind=constant"])
    assert scn.network.comm == IDEAL  # a constant delay of 0 by default
    scn = load(PAPER, ["network.sensing.every=10"])
    assert all(lk.model.every == 10 for lk in scn.links())


def test_set_kind_drops_the_old_kinds_keys():
    raw = with_network({"comm": {"delay": {"kind": "normal", "mean": 0.02, "std": 0.005}, "loss": {"p": 0.1}}})
    apply_override(raw, "network.comm.delay.kind=constant")
    assert raw["network"]["comm"]["delay"] == {"kind": "constant"}
    apply_override(raw, "network.comm.delay.value=0.01")
    apply_override(raw, "network.comm.loss.kind=gilbert-elliott")  # bernoulli (by default) -> GE keeps p
    assert raw["network"]["comm"]["loss"] == {"p": 0.1, "kind": "gilbert-elliott"}
    scn = from_dict(raw)
    assert scn.network.comm.delay == Delay(kind="constant", value=0.01)
    assert scn.network.comm.loss == Loss(kind="gilbert-elliott", p=0.1)
    scn = load(IMPAIRED, ["network.comm.loss.kind=bernoulli", "network.comm.delay.kind=uniform"])
    assert scn.network.comm.loss == Loss(kind="bernoulli", p=0.01)  # r, loss_bad, loss_good dropped
    assert scn.network.comm.delay == Delay(kind="uniform")
    assert link(scn, 3, 4).model.loss == Loss(kind="bernoulli", p=0.5)  # the override is its own


def test_set_kind_to_the_same_kind_keeps_every_key():
    raw = with_network({"comm": {"delay": {"kind": "constant", "value": 0.01, "mean": 0.1}}})
    apply_override(raw, "network.comm.delay.kind=constant")
    assert raw["network"]["comm"]["delay"] == {"kind": "constant", "value": 0.01, "mean": 0.1}
    assert "network.comm.delay: unknown key 'mean'" in error_of(raw)  # the file's mistake is not hidden


def test_set_an_unknown_kind_keeps_the_keys_and_names_the_kind():
    with pytest.raises(ScenarioError, match=r"^network\.comm\.delay\.kind: got 'gamma'; allowed: constant"):
        load(IMPAIRED, ["network.comm.delay.kind=gamma"])


def test_set_a_key_of_the_wrong_channel_is_an_error():
    with pytest.raises(ScenarioError, match=r"^network\.comm: unknown key 'noise'"):
        load(PAPER_FILTER, ["network.comm.noise.std=0.1"])


def test_set_agent_timing():
    scn = load(PAPER_FILTER, ["agents.3.period=5", "agents.3.offset=2"])
    assert (scn.agent(3).period, scn.agent(3).offset) == (5, 2)
    assert all(scn.agent(i).period == 1 for i in (1, 2, 4, 5, 6))
    assert (link(scn, 3, 2).src_period, link(scn, 3, 4).src_offset) == (5, 2)
    with pytest.raises(ScenarioError, match=r"^agents\.3\.period: must be >= 1 step, got 0$"):
        load(PAPER_FILTER, ["agents.3.period=0"])


def test_set_the_link_list_as_a_toml_value():
    scn = load(PAPER_FILTER, ['network.links=[{ from = 1, to = 2, channel = "comm", duplicate = 0.5 }]'])
    assert link(scn, 1, 2).model.duplicate == 0.5 and link(scn, 2, 1).model == IDEAL


# --------------------------------------------------------------------------- warnings
def test_sensing_table_under_algorithm_2_warns():
    scn = from_dict(with_network({"sensing": {"noise": {"std": 0.05}}}))
    assert scn.warnings == (
        "network.sensing: set, but algorithm 2 reads the comm channel; it has no effect in this run",
    )
    assert scn.ideal_network  # the comm links it reads are ideal


def test_comm_table_under_algorithm_1_warns():
    scn = from_dict(with_network({"comm": {"duplicate": 0.1}}, algorithm=1))
    warns = [w for w in scn.warnings if w.startswith("network.")]
    assert warns == ["network.comm: set, but algorithm 1 reads the sensing channel; it has no effect in this run"]


def test_impaired_example_warns_only_about_its_sensing_table():
    scn = load(IMPAIRED)
    assert scn.warnings == (
        "network.sensing: set, but algorithm 2 reads the comm channel; it has no effect in this run",
    )
    assert all("\n" not in w for w in scn.warnings)


def test_realtime_timing_in_lockstep_warns():
    raw = base()
    raw["agents"][1]["clock_skew"] = 0.01
    raw["agents"][3]["jitter"] = 1e-3
    raw["agents"][0]["period"] = 2  # period and offset apply in lockstep too: no warning
    scn = from_dict(raw)
    assert scn.warnings == (
        'agents.2.clock_skew, agents.4.jitter: set, but run.mode is "lockstep"; '
        "clock_skew and jitter apply to realtime runs only",
    )
    raw["run"]["mode"] = "realtime"
    assert from_dict(raw).warnings == ()


def test_lockstep_timing_warning_is_short_for_many_agents():
    raw = base()
    for a in raw["agents"]:
        a.update(clock_skew=0.01, jitter=1e-3)
    (w,) = from_dict(raw).warnings
    assert w.startswith("agents.1.clock_skew, agents.1.jitter, agents.2.clock_skew") and "and 3 more" in w


# --------------------------------------------------------------------------- agents named by id
def test_errors_name_an_agent_by_its_id_not_its_place():
    raw = base()
    for a, new_id in zip(raw["agents"], (10, 20, 30, 40), strict=True):
        a["id"] = new_id
    raw["graph"] = {"edges": [[10, 20], [20, 30], [30, 40], [40, 10]]}
    raw["agents"][2]["x0"] = [0.0, 0.0, 0.0]  # the third entry: id 30
    msg = error_of(raw)
    assert msg.startswith("agents.30.x0: has 3 components but agents.10.x0"), msg
    raw["agents"][2]["x0"] = [0.0, 0.0]
    raw["agents"][3]["jitter"] = -1.0
    assert error_of(raw).startswith("agents.40.jitter: must be >= 0 seconds")
    # the same name --set uses: agents.40.jitter fixes it
    fixed = copy.deepcopy(raw)
    apply_override(fixed, "agents.40.jitter=0.0")
    assert from_dict(fixed).agent(40).jitter == 0.0


def test_an_agent_without_a_usable_id_is_named_by_its_place():
    raw = base()
    raw["agents"][1]["id"] = "two"
    assert error_of(raw).startswith("agents[1].id: expected an integer")
    raw = base()
    raw["agents"][3]["id"] = 1
    assert error_of(raw).startswith("agents[3].id: duplicate id 1 (agents[0] has it too)")


# --------------------------------------------------------------------------- --set into network.links
def test_set_addresses_a_link_override_by_index():
    raw = with_network({"links": [{"from": 1, "to": 2, "channel": "comm", "loss": {"p": 0.5}}]})
    apply_override(raw, "network.links.0.loss.p=0.8")
    assert link(from_dict(raw), 1, 2).model.loss.p == 0.8
    # index len adds an entry, filled in by further items
    for item in ("network.links.1.from=2", "network.links.1.to=3", "network.links.1.channel=comm",
                 "network.links.1.loss.p=0.25"):  # fmt: skip
        apply_override(raw, item)
    scn = from_dict(raw)
    assert link(scn, 2, 3).model.loss.p == 0.25 and link(scn, 1, 2).model.loss.p == 0.8
    assert link(scn, 3, 2).model.loss.p == 0.0


def test_set_into_a_list_out_of_range_or_by_name_is_one_line():
    raw = with_network({"links": [{"from": 1, "to": 2, "channel": "comm", "loss": {"p": 0.5}}]})
    with pytest.raises(ScenarioError, match=r"network\.links has 1 entries; give an index 0\.\.0 \(or 1 to add one\)"):
        apply_override(raw, "network.links.5.loss.p=0.8")
    with pytest.raises(ScenarioError, match=r"network\.links is a list; address an entry by its index"):
        apply_override(raw, "network.links.first.loss.p=0.8")


def test_set_replaces_the_whole_link_list():
    raw = base()
    apply_override(raw, 'network.links=[{from=3,to=4,channel="comm",loss={p=0.8}}]')
    assert link(from_dict(raw), 3, 4).model.loss.p == 0.8


# --------------------------------------------------------------------------- delay resolution
def test_a_delay_between_steps_warns_once_naming_the_value_used():
    raw = with_network({"comm": {"delay": {"value": 0.0035}}})
    scn = from_dict(raw)
    got = [w for w in scn.warnings if "whole number of steps" in w]
    assert got == [
        "network.comm.delay.value: 0.0035 s is not a whole number of steps of run.dt = 0.001 s; a message is "
        "usable from the first step at or after its delay, so the run uses 0.004 s (4 steps)"
    ]
    # and the run does use 4 steps: the same link schedule as a delay of exactly 0.004 s
    assert delay_steps(0.0035, 1e-3) == delay_steps(0.004, 1e-3) == 4


@pytest.mark.parametrize("value", [0.0, 0.004, 0.02, 0.123])
def test_a_delay_of_whole_steps_does_not_warn(value):
    scn = from_dict(with_network({"comm": {"delay": {"value": value}}}))
    assert not [w for w in scn.warnings if "steps of run.dt" in w]


def test_delay_resolution_warns_for_link_overrides_and_samples_of_the_read_channel_only():
    net = {
        "comm": {"delay": {"kind": "empirical", "samples": [0.001, 0.0015, 0.0025]}},
        "links": [{"from": 1, "to": 2, "channel": "comm", "delay": {"value": 0.0021}}],
        "sensing": {"delay": {"value": 0.0005}},
    }
    ws = [w for w in from_dict(with_network(net)).warnings if "steps of run.dt" in w]
    assert len(ws) == 2
    assert ws[0].startswith("network.comm.delay.samples: 2 of 3 delays are not whole steps")
    assert ws[1].startswith("network.links[0].delay.value: 0.0021 s") and "0.003 s (3 steps)" in ws[1]
    # Algorithm 1 reads sensing: its 0.5 ms warns, the comm delays do not
    ws1 = [w for w in from_dict(with_network(net, algorithm=1)).warnings if "steps of run.dt" in w]
    assert len(ws1) == 1 and ws1[0].startswith("network.sensing.delay.value: 0.0005 s")
    assert "0.001 s (1 steps)" in ws1[0]
