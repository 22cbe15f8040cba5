"""A noisy run's step check: the same realization compared run by run, different ones judged over seeds.

The levels draw the same realization when each random link carries its messages at the same
times at every step (an interval in seconds); a link that carries a message every step carries
more at a finer step, and there each step runs at ``run.check_seeds`` seeds and is judged on the
seeds' means. The suite skips the default check (tests/conftest.py): these tests unset it.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest

from sim.cli import main
from sim.results.convergence import TAIL_METRICS, judge, judge_seeds
from sim.results.intervals import difference_ci, t_quantile_975

ARM = Path(__file__).resolve().parent / "data" / "arm-team.toml"
SHORT = ("run.dt=2.5e-4", "run.T=4", "run.tail_from=2")  # the arm team at a step that runs, over a short run


@pytest.fixture(autouse=True)
def checked_by_default(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """These tests see ``hetdat sim`` as a user does: the suite's skip of the check is unset."""
    monkeypatch.delenv("HETDAT_STEP_CHECK", raising=False)
    yield


def sim(tmp_path: Path, *sets: str, flags: tuple[str, ...] = ()) -> list[str]:
    argv = ["sim", str(ARM), *flags, "--no-figure", "--out", str(tmp_path)]
    for s in sets:
        argv += ["--set", s]
    return argv


def test_per_step_noise_is_judged_over_seeds_where_the_bare_tolerance_would_fail_it(tmp_path: Path, capsys) -> None:
    # Measured: at sensing noise 0.02 drawn every step, the given seed's run moves 26 % (mean error)
    # from dt to dt / 2, but over 5 seeds every change lies within the tolerance or the seeds' interval.
    code = main(sim(tmp_path, *SHORT, "network.sensing.noise.std=0.02"))
    cap = capsys.readouterr()
    assert "each is run at 5 seeds (run.seed 0..4" in cap.err and "5 times the check" in cap.err
    assert cap.err.index("5 times the check") < cap.err.index("the step check took")  # the cost comes first
    summ = json.loads((tmp_path / "summary.json").read_text())
    conv = summ["convergence"]
    assert conv["realization"] == "different" and conv["seeds"] == 5 and conv["seed_values"] == [0, 1, 2, 3, 4]
    assert conv["dt"] == [2.5e-4, 1.25e-4]
    by = conv["by_seeds"]
    for k in TAIL_METRICS:
        assert len(by[k]["values"]) == 2 and all(len(v) == 5 for v in by[k]["values"])
        assert by[k]["means"] == conv["metrics"][k] and all(h > 0 for h in by[k]["half_widths"])
        assert by[k]["decided_by"][0] in ("tolerance", "interval")
    assert any(by[k]["decided_by"] == ["interval"] for k in TAIL_METRICS)
    # the outputs stay the given seed's run, and seed 0's run by run at the bare tolerance says NOT converged
    seed0 = [{k: by[k]["values"][i][0] for k in TAIL_METRICS} for i in range(2)]
    assert seed0[0]["tracking_error_max_tail"] == summ["metrics"]["tracking_error_max_tail"]
    assert judge(conv["dt"], seed0, 1.0)["converged"] is False
    assert conv["converged"] is True and code == 0
    assert cap.out.startswith("converged in dt over 5 seeds:") and "the seeds do not resolve that change" in cap.out


def test_a_loss_drift_beyond_the_seeds_interval_stays_not_converged(tmp_path: Path, capsys) -> None:
    # Per-step comm loss under Algorithm 2: the mean error's drift is real, the seeds agree on it to
    # far less than the drift, so the interval does not excuse it (bare and seeds both say NOT converged).
    sets = (*SHORT, "algorithm.id=2", "network.comm.loss.p=0.3")
    assert main(sim(tmp_path, *sets, flags=("--check-seeds", "3"))) == 1
    out = capsys.readouterr().out
    assert out.startswith("NOT converged in dt over 3 seeds: mean_error_max_tail's mean moved by")
    conv = json.loads((tmp_path / "summary.json").read_text())["convergence"]
    assert conv["realization"] == "different" and conv["seeds"] == 3
    assert conv["by_seeds"]["mean_error_max_tail"]["decided_by"][0] == "neither"
    assert conv["converged"] is False and conv["dt"] == [2.5e-4, 1.25e-4, 6.25e-5]


@pytest.mark.parametrize(
    "sets",
    [
        ("algorithm.id=2", "network.comm.loss.p=0.3", "network.comm.every_s=0.001"),
        ('network.sensing.noise={kind="ou",std=0.02,tau_s=0.01}', "network.sensing.every_s=0.001"),
    ],
    ids=["comm-every_s", "ou-noise-sensing-every_s"],
)
def test_messages_that_keep_their_times_are_compared_as_the_same_realization(tmp_path: Path, capsys, sets) -> None:
    main(sim(tmp_path, *SHORT, *sets, flags=("--json",)))
    cap = capsys.readouterr()
    conv = json.loads(cap.out)["convergence"]
    assert conv["checked"] is True and conv["realization"] == "same"
    assert "by_seeds" not in conv and "seeds" not in conv and "seeds" not in cap.err
    assert not any("draws" in n or "seeds" in n for n in conv["notes"])


def test_check_seeds_below_2_is_refused_naming_the_key(tmp_path: Path, capsys) -> None:
    assert main(sim(tmp_path, *SHORT, "run.check_seeds=1")) == 2
    assert "run.check_seeds: the seeds' interval needs at least 2 seeds" in capsys.readouterr().err
    assert main(sim(tmp_path, *SHORT, flags=("--check-seeds", "1"))) == 2
    assert "run.check_seeds" in capsys.readouterr().err


def test_the_interval_rule_and_the_tolerance_rule_decide_as_said() -> None:
    a, b = [1.0, 1.2, 0.8, 1.1, 0.9], [1.3, 1.5, 1.1, 1.4, 1.2]  # means 1.0 and 1.3, each spread 0.158
    d, h = difference_ci(a, b)
    assert d == pytest.approx(-0.3)
    assert h == pytest.approx(t_quantile_975(8) * 0.158114 * (2 / 5) ** 0.5, rel=1e-5)  # pooled, 8 df
    assert t_quantile_975(8) == pytest.approx(2.306004, abs=1e-6)

    def level(vals: list[float]) -> list[dict[str, float]]:
        return [{k: v for k in TAIL_METRICS} for v in vals]

    wide = judge_seeds([1e-3, 5e-4], [level(a), level([v + 0.1 for v in a])], 1.0, 0.05, seeds=range(5))
    assert wide["by_seeds"]["tracking_error_max_tail"]["decided_by"] == ["interval"] and wide["converged"] is True
    apart = judge_seeds([1e-3, 5e-4], [level(a), level(b)], 1.0, 0.05)
    assert apart["by_seeds"]["tracking_error_max_tail"]["decided_by"] == ["neither"] and apart["converged"] is False
    close = judge_seeds([1e-3, 5e-4], [level(a), level([v * 1.01 for v in a])], 1.0, 0.05)
    assert close["by_seeds"]["tracking_error_max_tail"]["decided_by"] == ["tolerance"]
    lost = judge_seeds([1e-3, 5e-4], [level(a)[:4] + [{"diverged": True}], level(a)], 1.0, 0.05, seeds=range(5))
    assert lost["converged"] is False and lost["diverged_seeds"] == [[4], []]
    assert lost["by_seeds"]["tracking_error_max_tail"]["decided_by"] == [None]
