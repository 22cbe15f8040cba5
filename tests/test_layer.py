"""The boundary layer's time constant as a scenario key, and each algorithm compared at its best tuning."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from test_golden_runs import CASES, GOLDEN, TEAM, trajectory_digest

from agents.model.controllers import AUTO_EPS_STEP_RATIO, LAYER_TIME_S, auto_eps
from sim.engine.batch import simulate
from sim.results.summary import time_model
from sim.scenario.fields import ScenarioError
from sim.scenario.model import load
from sim.study.crossover import TRACK, crossing
from sim.study.dataset import Stat, Sweep
from sim.study.envelope import best_at, cell_keys, envelope_block, envelope_crossings, tuning_keys
from sim.study.plan import make_plan
from sim.study.report.write import write_report
from sim.study.store import read_results
from sim.study.sweep import run_sweep

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "examples" / "paper.toml"
ROBUST = ["algorithm.mode=robust"]


# --------------------------------------------------------------------------- algorithm.layer_s


@pytest.mark.parametrize("alg", [1, 2])
@pytest.mark.parametrize("factor", [0.5, 2.0, 8.0])
def test_layer_s_sets_the_auto_width_to_k_times_the_time_constant(alg, factor):
    layer = factor * LAYER_TIME_S
    fine = [*ROBUST, f"algorithm.id={alg}", "run.dt=2.5e-4"]  # a step of at most 1.6 layer_s: never widened
    scn = load(PAPER, [*fine, f"algorithm.layer_s={layer!r}"])
    base = load(PAPER, fine)
    assert scn.stiffest_gain == base.stiffest_gain > 0
    assert scn.options.eps == scn.stiffest_gain * layer
    assert scn.options.eps == pytest.approx(factor * base.options.eps, rel=1e-12)
    assert scn.options.eps_auto and scn.layer_s == layer
    assert f"{layer * 1e3:g} ms (algorithm.layer_s" in scn.eps_rule
    tm = time_model(scn)
    assert tm["layer_s"] == layer and tm["eps"] == scn.options.eps
    # the networked agent takes its width from the scenario it resolves, so it has the same one
    assert all(a.options.eps == scn.options.eps for a in scn.agents)
    assert scn.agent(scn.ids[0]).options.eps == scn.options.eps


def test_a_layer_shorter_than_the_step_allows_is_widened_to_the_step():
    # eps = k x max(layer_s, control interval / 1.6): at dt = 1 ms a 0.3125 ms layer is widened to 0.625 ms
    scn = load(PAPER, [*ROBUST, "run.dt=1e-3", f"algorithm.layer_s={LAYER_TIME_S / 2!r}"])
    assert scn.options.eps == scn.stiffest_gain * 1e-3 / AUTO_EPS_STEP_RATIO
    assert "widened from k x layer_s = k x 0.3125 ms" in scn.eps_rule


def test_a_held_input_widens_the_layer_only_past_its_own_time_constant():
    # a 4 ms control interval: the width is k x 4 ms / 1.6 = k x 2.5 ms unless layer_s asks for more
    sets = [*ROBUST, "algorithm.id=2", "run.control_period_s=0.004"]
    widened = load(PAPER, sets)
    k = widened.stiffest_gain
    assert widened.options.eps == pytest.approx(k * 0.004 / AUTO_EPS_STEP_RATIO, rel=1e-12)
    assert "widened from k x layer_s" in widened.eps_rule
    wide = load(PAPER, [*sets, "algorithm.layer_s=0.005"])
    assert wide.options.eps == k * 0.005
    assert "widened" not in wide.eps_rule
    assert auto_eps(k, 0.004, 0.005) == wide.options.eps


def test_the_default_layer_is_the_same_scenario_and_the_same_bits():
    for case in ("alg1", "alg2"):
        plain = load(TEAM, CASES[case])
        given = load(TEAM, [*CASES[case], f"algorithm.layer_s={LAYER_TIME_S!r}"])
        assert given.options == plain.options
        assert given.eps_rule == plain.eps_rule and given.warnings == plain.warnings
        assert trajectory_digest(simulate(given)) == GOLDEN[case]


@pytest.mark.parametrize("bad", ["0", "-1e-3", "inf", "nan", '"fast"', "true"])
def test_a_bad_layer_s_names_the_field(bad):
    with pytest.raises(ScenarioError, match=r"algorithm\.layer_s"):
        load(PAPER, [*ROBUST, f"algorithm.layer_s={bad}"])


def test_a_layer_s_beside_a_numeric_eps_is_a_warning_that_it_has_no_effect():
    scn = load(PAPER, [*ROBUST, "algorithm.eps=0.3", "algorithm.layer_s=0.002"])
    assert scn.options.eps == 0.3 and scn.layer_s is None
    (warn,) = [w for w in scn.warnings if "layer_s" in w]
    assert warn.startswith("algorithm.layer_s:") and "no effect" in warn
    assert time_model(scn)["layer_s"] is None
    paper = load(PAPER, ["algorithm.layer_s=0.002"])  # the paper's mode: sgn has no layer
    assert any(w.startswith("algorithm.layer_s:") and "sgn" in w for w in paper.warnings)
    assert not [w for w in load(PAPER, [*ROBUST, "algorithm.layer_s=0.002"]).warnings if "layer_s" in w]


# --------------------------------------------------------------------------- the envelope, synthetic


DELAY = "network.comm.delay.value"
LAYER = "algorithm.layer_s"
L1, L2 = LAYER_TIME_S, 4 * LAYER_TIME_S


def _sweep(errors: dict[tuple[int, float, float], list[float | None]]) -> Sweep:
    """A data set of rows: (algorithm, delay, layer) -> each seed's tail error (None: diverged)."""
    rows = []
    for (alg, d, layer), errs in errors.items():
        for seed, e in enumerate(errs):
            rows.append({
                "algorithm": alg, "algorithm.id": alg, DELAY: d, LAYER: layer, "seed": seed,
                TRACK: e, "diverged": e is None, "converged": None,
            })  # fmt: skip
    grid = {"algorithm.id": [1, 2], DELAY: [0.0, 0.002, 0.004], LAYER: [L1, L2]}
    manifest = {"identity": {"grid": grid, "repeat": 2}, "scenario_raw": {"algorithm": {"mode": "robust"}}}
    return Sweep(Path("synthetic"), manifest, grid, rows)


def _errors() -> dict[tuple[int, float, float], list[float | None]]:
    e: dict[tuple[int, float, float], list[float | None]] = {}
    for d in (0.0, 0.002, 0.004):
        e[(1, d, L1)] = [0.50, 0.52]  # Algorithm 1 does not read the delay
        e[(1, d, L2)] = [0.49, 0.51] if d != 0.004 else [0.01, None]  # lowest seed, but a seed diverged
        # Algorithm 2: the default layer grows fast with the delay, the wide one slowly
        e[(2, d, L1)] = [0.1 + 200 * d, 0.1 + 200 * d + 0.01]
        e[(2, d, L2)] = [0.3 + 60 * d, 0.3 + 60 * d + 0.01]
    return e


def test_the_envelope_takes_the_best_tuning_that_did_not_diverge():
    sw = _sweep(_errors())
    assert tuning_keys(sw, 1) == [LAYER] and tuning_keys(sw, 2) == [LAYER]
    assert cell_keys(sw) == [DELAY]
    b = best_at(sw, 1, {DELAY: 0.004})
    assert b.tuning == {LAYER: L1}  # L2 has the lowest seed there, but one of its seeds diverged
    assert b.best.mean == pytest.approx(0.51) and b.diverged == 1 and b.tunings == 2
    assert best_at(sw, 1, {DELAY: 0.0}).tuning == {LAYER: L2}
    assert best_at(sw, 2, {DELAY: 0.0}).tuning == {LAYER: L1}
    far = best_at(sw, 2, {DELAY: 0.004})
    assert far.tuning == {LAYER: L2} and far.best.mean == pytest.approx(0.545)
    assert far.default is not None and far.default.mean == pytest.approx(0.905)
    assert far.best.half is not None and far.best.half > 0


def test_every_tuning_diverged_is_a_diverged_cell():
    e = _errors()
    e[(2, 0.004, L1)] = [None, 1.0]
    e[(2, 0.004, L2)] = [None, None]
    b = best_at(_sweep(e), 2, {DELAY: 0.004})
    assert b.tuning is None and b.best.mean is None and b.diverged == b.tunings == 2


def test_the_envelopes_cross_later_than_the_default_tuning():
    sw = _sweep(_errors())
    (c,) = envelope_crossings(sw)
    assert c.key == DELAY and c.default is not None
    # by hand: the default crosses where 0.105 + 200 d = 0.51 (d = 2.025 ms); Algorithm 2's envelope
    # (0.105, 0.425, 0.545) crosses Algorithm 1's (0.50, 0.50, 0.51) at 2 + 2 x 0.075 / 0.11 ms
    assert c.default.value == pytest.approx(0.405 / 200, rel=1e-9)
    assert c.envelope.value == pytest.approx(0.002 + 0.002 * 0.075 / 0.11, rel=1e-9)
    e1 = [Stat(0.50, None, 2, 0), Stat(0.50, None, 2, 0), Stat(0.51, None, 2, 0)]
    e2 = [Stat(0.105, None, 2, 0), Stat(0.425, None, 2, 0), Stat(0.545, None, 2, 0)]
    assert c.envelope.value == pytest.approx(crossing([0.0, 0.002, 0.004], e1, e2).value, rel=1e-9)
    assert c.envelope.value > c.default.value + 1e-3
    block = envelope_block(sw)
    assert block is not None and block["default_tuning"] == {"1": {LAYER: L1}, "2": {LAYER: L1}}
    assert [x["cell"] for x in block["cells"]] == [{DELAY: d} for d in (0.0, 0.002, 0.004)]
    json.dumps(block)


def test_a_gain_only_one_algorithm_reads_tunes_that_one_only():
    e = {}
    for alg in (1, 2):
        for d in (0.0, 0.002):
            for eta in (1.5, 3.0):
                # Algorithm 1 does not read eta: its runs are the same at both values
                e[(alg, d, eta)] = [0.5, 0.5] if alg == 1 else [0.2 + eta / 10 + 100 * d] * 2
    rows = [
        {"algorithm": a, "algorithm.id": a, DELAY: d, "algorithm.eta": eta, "seed": s, TRACK: v, "diverged": False}
        for (a, d, eta), vs in e.items()
        for s, v in enumerate(vs)
    ]
    grid = {"algorithm.id": [1, 2], DELAY: [0.0, 0.002], "algorithm.eta": [1.5, 3.0]}
    sw = Sweep(Path("s"), {"identity": {"grid": grid}, "scenario_raw": {}}, grid, rows)
    assert tuning_keys(sw, 1) == [] and tuning_keys(sw, 2) == ["algorithm.eta"]
    assert best_at(sw, 1, {DELAY: 0.0}).tuning == {}
    b = best_at(sw, 2, {DELAY: 0.002})
    assert b.tuning == {"algorithm.eta": 1.5}
    assert b.default is not None and b.default.mean == pytest.approx(0.2 + 0.3 + 0.2)  # Gains' eta = 3


# --------------------------------------------------------------------------- a tiny real sweep


def test_a_sweep_of_the_layer_gives_the_envelope_in_the_report(tmp_path):
    short = [*ROBUST, "run.T=1.0", "run.tail_from=0.5", "run.sample_dt=0.01"]
    grid = {"algorithm.id": [1, 2], DELAY: [0.0, 0.004], LAYER: [L1, L2]}
    run_sweep(make_plan(PAPER, short, grid, repeat=1), tmp_path / "layer", jobs=1, progress=False)
    rows = read_results(tmp_path / "layer")
    eps = {(r["algorithm"], r[LAYER]): r["eps"] for r in rows}
    for alg in (1, 2):
        assert eps[(alg, L2)] == pytest.approx(4 * eps[(alg, L1)], rel=1e-12)
    path = write_report([tmp_path / "layer"], tmp_path / "report")
    text = path.read_text()
    assert "## Algorithms at their best (the envelope)" in text
    assert "at the default tuning it" in text
    block = json.loads((tmp_path / "report" / "report.json").read_text())["envelope"]
    assert block["tuning_keys"] == {"1": [LAYER], "2": [LAYER]}
    assert len(block["cells"]) == 2 and len(block["crossovers"]) == 1
    for cell in block["cells"]:
        for alg in ("1", "2"):
            assert cell[alg]["best"] <= cell[alg]["default"]


def test_a_folder_without_the_layer_merges_with_one_that_sweeps_it(tmp_path):
    # the main sweep does not vary the layer: its runs are at the default, and the report merges the two
    short = [*ROBUST, "run.T=1.0", "run.tail_from=0.5", "run.sample_dt=0.01"]
    plain = {"algorithm.id": [1, 2], DELAY: [0.0, 0.004], "network.comm.loss.p": [0.0, 0.2]}
    layer = {"algorithm.id": [1, 2], DELAY: [0.0, 0.004], LAYER: [L1, L2]}
    run_sweep(make_plan(PAPER, short, plain, repeat=1), tmp_path / "plain", jobs=1, progress=False)
    run_sweep(make_plan(PAPER, short, layer, repeat=1), tmp_path / "layer", jobs=1, progress=False)
    write_report([tmp_path / "plain", tmp_path / "layer"], tmp_path / "report")
    rep = json.loads((tmp_path / "report" / "report.json").read_text())
    assert len(rep["merged"]) == 2 and rep["not_merged"] == []
    assert rep["grid"][LAYER] == [L1, L2]
    block = rep["envelope"]
    assert block["default_tuning"]["2"] == {LAYER: L1}
    lossy = [c for c in block["cells"] if c["cell"]["network.comm.loss.p"] == 0.2]
    assert lossy and all(c["2"]["tunings"] == 1 and c["2"]["best"] == c["2"]["default"] for c in lossy)


def test_a_line_with_one_tuning_is_not_an_envelope_finding():
    from sim.study.report.envelope import envelope_section

    e = _errors()
    e = {k: v for k, v in e.items() if k[2] == L1}  # only the default layer has runs
    sw = _sweep(e)
    (c,) = envelope_crossings(sw)
    assert not c.tuned and c.envelope.value == c.default.value
    sec, _, facts = envelope_section(sw)
    assert sec is not None and facts == []


def test_the_networked_agents_run_the_engine_bits_at_another_layer():
    from equivalence import check_equivalent

    scn = load(TEAM, [*CASES["alg2"], f"algorithm.layer_s={4 * LAYER_TIME_S!r}"])
    assert scn.options.eps == pytest.approx(4 * load(TEAM, CASES["alg2"]).options.eps, rel=1e-12)
    eq = check_equivalent(scn)
    assert eq.max_diff == 0.0
    assert trajectory_digest(eq.result) != GOLDEN["alg2"]  # a different layer is a different run
