"""The compiled engine: the agent's Python laws to the bit, batches, its cache, and an agent process without numba."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from agents.model.plants import TwoLinkArm
from agents.model.stepper import AgentStepper
from sim.engine import compiled
from sim.engine.batch import simulate, simulate_batch
from sim.scenario.model import from_dict, load

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
SHORT = ["run.T=2.0", "run.tail_from=1.0", "run.sample_dt=0.01"]
ARMS = [f'agents.{i}.plant={{ model = "two-link-arm", m1 = 1.0, m2 = 0.8, lc2 = 0.4 }}' for i in (5, 6)] + [
    f"agents.{i}.theta_hat0=[0.0, 0.0, 0.0, 0.0, 0.0]" for i in (5, 6)
]
IMPAIRED = {
    1: ["network.sensing.loss.kind=bernoulli", "network.sensing.loss.p=0.05", "network.sensing.noise.std=0.01"],
    2: ["network.comm.delay.kind=normal", "network.comm.delay.mean=0.02", "network.comm.delay.std=0.005",
        "network.comm.loss.kind=gilbert-elliott", "network.comm.loss.p=0.01", "network.comm.loss.r=0.3",
        "network.comm.stale_after=0.05"],
}  # fmt: skip


def same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    """Equal to the bit, NaN where the other is NaN."""
    if a is None or b is None:
        return a is b
    return bool(np.array_equal(a, b, equal_nan=True))


def lockstep_alg1(scn):
    """Algorithm 1 stepped by one AgentStepper per agent on ideal links; positions and estimates per sample."""
    steppers = {a.id: AgentStepper(a, scn.run.dt) for a in scn.agents}
    xs, ths = [], []
    for k in range(scn.run.n_steps + 1):
        if k % scn.run.sample_every == 0 or k == scn.run.n_steps:
            xs.append([list(steppers[i].x) for i in scn.ids])
            ths.append([list(steppers[i].theta_hat) for i in scn.ids])
        if k == scn.run.n_steps:
            break
        held = {i: list(s.x) for i, s in steppers.items()}
        for a in scn.agents:
            steppers[a.id].step_alg1([held[j] for j in a.neighbours])
    return np.array(xs), ths


def test_two_link_arms_under_algorithm_1_equal_the_agents_python_to_the_bit() -> None:
    # The arm's regressor and acceleration (cos, sin, Cramer's rule): compiled against Python floats.
    with open(EXAMPLES / "paper.toml", "rb") as fh:
        raw = tomllib.load(fh)
    for a in raw["agents"][4:]:
        a["plant"] = {"model": "two-link-arm", "m1": 1.0, "m2": 0.8, "l1": 1.0, "lc1": 0.5, "lc2": 0.4}
        a["theta_hat0"] = [0.0] * 5
    for a in raw["agents"]:  # angles of a hundredth of the paper's positions (a tenth diverges at once)
        a["reference"]["amplitude"] = [0.01 * x for x in a["reference"]["amplitude"]]
        a["x0"] = [0.01 * x for x in a["x0"]]
    raw["algorithm"].update(mode="robust", eps=0.5)
    raw["run"].update(T=2.0, tail_from=1.0, sample_dt=0.01)
    scn = from_dict(raw)
    assert isinstance(scn.agent(5).plant, TwoLinkArm)
    res = simulate(scn)
    assert not res.diverged
    x, ths = lockstep_alg1(scn)
    np.testing.assert_array_equal(x, res.x)
    for n, a in enumerate(scn.agents):
        got = np.array([t[n] for t in ths]).reshape(len(ths), len(a.theta_hat0))
        np.testing.assert_array_equal(got, res.theta_hat[:, n, : len(a.theta_hat0)])


@pytest.mark.parametrize("algorithm", [1, 2])
def test_an_impaired_batch_equals_its_variants_run_alone_to_the_bit(algorithm: int) -> None:
    name = "paper.toml" if algorithm == 1 else "paper-filter.toml"
    sets = ["algorithm.mode=robust", "algorithm.eps=0.5"] if algorithm == 1 else []
    base = load(EXAMPLES / name, [*sets, *IMPAIRED[algorithm], *SHORT])
    rng = np.random.default_rng(7)
    scns = []
    for _ in range(3):
        agents = tuple(
            dataclasses.replace(a, x0=tuple(np.array(a.x0) + rng.normal(size=a.dim)), period=int(rng.integers(1, 3)))
            for a in base.agents
        )
        scns.append(dataclasses.replace(base, agents=agents))
    batch = simulate_batch(scns)
    for b, s in enumerate(scns):
        alone = simulate(s)
        for f in ("x", "v", "theta_hat", "p", "q"):
            assert same(getattr(batch.variant(b), f), getattr(alone, f)), (b, f)
        assert (batch.variant(b).link_counts.delivered == alone.link_counts.delivered).all()


def test_a_diverging_variant_stops_alone_and_the_others_run_on() -> None:
    calm = load(EXAMPLES / "paper.toml", ["run.T=1.0", "run.tail_from=0.5", "algorithm.mode=robust"])
    far = dataclasses.replace(calm.agents[0], x0=(2e8, 0.0))  # above the divergence limit from the start
    wild = dataclasses.replace(calm, agents=(far, *calm.agents[1:]))
    batch = simulate_batch([wild, calm])
    assert batch.diverged.tolist() == [True, False] and batch.diverged_at[0] == 0.0
    assert np.isnan(batch.x[0]).all()
    assert same(batch.variant(1).x, simulate(calm).x)
    assert batch.steps_done == calm.run.n_steps and batch.variant(0).steps_done == 0  # the run's; the variant's
    alone = simulate(wild)
    assert alone.diverged and alone.steps_done == 0 and np.isnan(alone.x).all()


def test_the_cache_folder_is_per_user_and_per_source(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    got = compiled.cache_dir()
    assert got.parent == tmp_path / "xdg" / "hetdat" / "numba"
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "nb"))
    assert compiled.cache_dir().parent == tmp_path / "nb" / "hetdat"
    assert compiled.cache_dir().name == got.name  # named after the sources, wherever it lives


def test_the_cache_key_covers_every_file_the_compiled_code_reads() -> None:
    import agents.channel.models
    import agents.channel.streams
    from agents.channel.loops import KERNELS
    from agents.model.laws import LAWS

    sources = compiled.compiled_sources()
    assert compiled.cache_dir().name == compiled.cache_key(sources)
    for fn in (*KERNELS, *LAWS):
        assert Path(fn.__code__.co_filename).resolve() in sources, fn.__name__
    assert Path(compiled.__file__).resolve() in sources
    assert Path(compiled.__file__).resolve().with_name("records.py") in sources  # the kernels' argument types
    # The constants the kernels read, from the modules that assign them (a kernel's file only imports them).
    assert Path(agents.channel.streams.__file__).resolve() in sources  # MAX_TRIES, P_*, SplitMix64's constants
    assert Path(agents.channel.models.__file__).resolve() in sources  # STEP_TOL


def test_the_cache_key_changes_with_any_byte_of_any_source(tmp_path: Path) -> None:
    sources = compiled.compiled_sources()
    copies = []
    for n, path in enumerate(sources):
        copy = tmp_path / f"{n}-{path.name}"
        copy.write_bytes(path.read_bytes())
        copies.append(copy)
    key = compiled.cache_key(copies)
    assert key == compiled.cache_key(sources)  # the bytes, not where they live
    for copy in copies:
        data = copy.read_bytes()
        copy.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
        assert compiled.cache_key(copies) != key, copy.name
        copy.write_bytes(data)
    assert compiled.cache_key(copies) == key


def test_a_second_process_loads_the_compiled_loop_from_the_cache() -> None:
    simulate(load(EXAMPLES / "paper.toml", ["algorithm.mode=robust", "run.T=0.1", "run.tail_from=0.0"]))
    code = (
        "from sim.engine import compiled; from sim.engine.batch import simulate; from sim.scenario.model import load;"
        "simulate(load('examples/paper.toml', ['algorithm.mode=robust', 'run.T=0.1', 'run.tail_from=0.0']));"
        "st = compiled.run_chunk.stats; print(sum(st.cache_hits.values()), sum(st.cache_misses.values()))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr
    hits, misses = map(int, out.stdout.split())
    assert (hits, misses) == (1, 0)
    assert "compiling the engine" not in out.stderr


def test_an_agent_process_never_imports_numba() -> None:
    # An agent's memory budget (60 MB) has no room for numba and LLVM: it steps the laws as Python.
    code = """
import sys
import agents.node.process
from agents.model.stepper import AgentStepper, NeighbourFilter
from agents.model.controllers import Switch
from agents.model.plants import TwoLinkArm
from agents.model.references import sinusoid
from agents.model.spec import AgentSpec, Gains, Options
ref = sinusoid([1.0, 2.0], [0.1, 0.2])
for alg, plant in ((1, TwoLinkArm()), (2, TwoLinkArm())):
    spec = AgentSpec(1, "euler-lagrange", (0.1, 0.2), (0.0, 0.0), plant, (0.0,) * 5, ref, Gains(), (2,), alg,
                     Options("sat", 0.3, "edge"))
    st = AgentStepper(spec, 1e-3)
    if alg == 1:
        st.step_alg1([[0.5, 0.5]])
    else:
        st.step_alg2([NeighbourFilter([0.5, 0.5], [0.0, 0.0], 3.0)])
    assert st.k == 1
print("numba" in sys.modules, "llvmlite" in sys.modules)
"""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "False"]
