"""The channel's draws come from exactly rounded operations only: each kind follows its law, the bits are golden.

The same bits on any CPU: numpy's vectorised ``log``/``exp``/``cos`` take SIMD code
paths that differ from the C library's in the last bit (on AVX-512 machines for
example), so the draws use none of them (:mod:`agents.channel.exact`). The golden
hashes below were computed once and must match on every machine; the whole file
runs a second time in a subprocess that emulates an older CPU.
"""

from __future__ import annotations

import ast
import hashlib
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.channel import exact
from agents.channel.counts import EDGES
from agents.channel.counts import delay_bins as delay_bins_of
from agents.channel.draws import draw_delays, draw_noise
from agents.channel.fates import message_fates
from agents.channel.loops import bind
from agents.channel.models import ChannelModel, Delay, Link, Loss
from agents.channel.schedule import LoopSchedule, Schedule
from agents.channel.table import link_table, message_steps

ROOT = Path(__file__).resolve().parents[1]
EDGES_INNER = EDGES[:-1]
N_KS = 100_000
DT = 1e-3


def ks_statistic(sample: np.ndarray, cdf) -> float:
    """Kolmogorov-Smirnov distance of ``sample`` from the law with distribution function ``cdf``."""
    x = np.sort(sample)
    f = np.array([cdf(v) for v in x])
    n = len(x)
    return float(max((np.arange(1, n + 1) / n - f).max(), (f - np.arange(n) / n).max()))


# The 0.1 % critical value of the one-sample KS statistic for large n: 1.949 / sqrt(n).
KS_CRITICAL = 1.949 / math.sqrt(N_KS)


def phi(x: float) -> float:
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


def link(model: ChannelModel, seed: int = 7, **kw: int) -> Link:
    return Link("comm", 3, 5, model, seed, **kw)


def delays(delay: Delay) -> np.ndarray:
    return draw_delays(link_table([link(ChannelModel(delay=delay))], DT), np.arange(N_KS))[0]


# --------------------------------------------------------------------------- each kind against its law
def test_sensing_noise_is_normal_with_its_std():
    std = 0.02
    tab = link_table([Link("sensing", 1, 2, ChannelModel(noise_std=std), 11)], DT)
    z = draw_noise(tab, np.zeros(N_KS, dtype=np.int64), np.arange(N_KS), 3) / std
    for c in range(3):
        assert abs(z[:, c].mean()) < 5 / math.sqrt(N_KS)
        assert abs(z[:, c].var() - 1.0) < 5 * math.sqrt(2 / N_KS)
        assert ks_statistic(z[:, c], phi) < KS_CRITICAL, c
    assert abs(np.corrcoef(z[:, 0], z[:, 1])[0, 1]) < 5 / math.sqrt(N_KS)  # the components are independent


def test_uniform_delay_follows_its_law():
    lo, hi = 0.002, 0.01
    d = delays(Delay("uniform", low=lo, high=hi))
    assert ks_statistic(d, lambda v: (v - lo) / (hi - lo)) < KS_CRITICAL


@pytest.mark.parametrize("mean,std", [(0.02, 0.005), (0.005, 0.01)])
def test_normal_delay_follows_the_normal_law_truncated_at_zero(mean, std):
    d = delays(Delay("normal", mean=mean, std=std))
    z0 = phi(-mean / std)
    assert d.min() >= 0.0
    assert ks_statistic(d, lambda v: (phi((v - mean) / std) - z0) / (1 - z0)) < KS_CRITICAL


@pytest.mark.parametrize("shape", [1.5, 3.0])
def test_pareto_delay_follows_its_law(shape):
    scale = 0.002
    d = delays(Delay("pareto", scale=scale, shape=shape))
    assert d.min() >= scale
    assert ks_statistic(d, lambda v: 1.0 - (scale / v) ** shape) < KS_CRITICAL


def test_bernoulli_loss_and_duplicates_have_their_rates():
    tab = link_table([link(ChannelModel(loss=Loss("bernoulli", p=0.3), duplicate=0.2))], DT)
    f = message_fates(tab, 0, N_KS, DT)
    assert abs(f.lost.mean() - 0.3) < 5 * math.sqrt(0.3 * 0.7 / N_KS)
    sent = ~f.lost[0]
    assert abs(f.duplicate[0][sent].mean() - 0.2) < 5 * math.sqrt(0.2 * 0.8 / sent.sum())


# --------------------------------------------------------------------------- exact arithmetic only
def test_the_exact_functions_match_the_c_library_to_their_stated_accuracy():
    x = np.random.default_rng(1).random(20_000) * 1e3 + 1e-300
    assert max(abs(exact.log_scalar(v) - math.log(v)) / abs(math.log(v) or 1.0) for v in x) < 4.5e-16
    y = (np.random.default_rng(2).random(20_000) - 0.5) * 100
    assert max(abs(exact.exp_scalar(v) - math.exp(v)) / math.exp(v) for v in y) < 2.5e-16
    assert np.array_equal(exact.log_array(x), np.array([exact.log_scalar(v) for v in x]))
    assert np.array_equal(exact.exp_array(y), np.array([exact.exp_scalar(v) for v in y]))
    from agents.channel.normal import normal_array, normal_scalar

    key = np.arange(2000, dtype=np.uint64) * np.uint64(0x9E3779B97F4A7C15)
    j = np.arange(2000, dtype=np.uint64)
    with np.errstate(over="ignore"):
        scalar = np.array([normal_scalar(k, c) for k, c in zip(key, j, strict=True)])
    assert np.array_equal(normal_array(key, j), scalar)  # wedge and tail draws among them


TRANSCENDENTAL = {"log", "log1p", "log2", "log10", "exp", "expm1", "exp2", "power", "pow", "sin", "cos", "tan",
                  "arctan2", "atan2", "hypot", "sinh", "cosh", "tanh", "erf"}  # fmt: skip


def test_the_draws_modules_call_no_transcendental_function():
    bad = []
    for name in ("exact", "streams", "draws", "fates", "loops", "table", "schedule"):
        path = ROOT / "agents" / "channel" / f"{name}.py"
        for node in ast.walk(ast.parse(path.read_text())):
            if (
                isinstance(node, ast.Attribute)
                and isinstance(node.value, ast.Name)
                and node.value.id in ("np", "math", "numpy")
                and node.attr in TRANSCENDENTAL
            ):
                bad.append(f"{path.name}:{node.lineno}: {node.value.id}.{node.attr}")
            constant = (
                all(isinstance(v, (ast.Constant, ast.UnaryOp)) for v in (node.left, node.right))
                if isinstance(node, ast.BinOp)
                else False
            )  # a literal such as 2.0**-53 is folded once, exactly
            if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Pow) and not constant:
                bad.append(f"{path.name}:{node.lineno}: **")
    assert bad == []


def test_the_compiled_draws_call_no_transcendental_and_contract_no_multiply_add():
    import numba

    from sim.engine import compiled

    loops = bind(numba.njit)  # not from the cache: numba inspects only what it compiled in this process
    tab = link_table(
        [link(ChannelModel(delay=Delay(kind, **kw), loss=Loss("gilbert-elliott", p=0.1, r=0.3), duplicate=0.1))
         for kind, kw in (("normal", {"mean": 0.01, "std": 0.005}), ("pareto", {"scale": 0.002, "shape": 2.0}))],
        DT,
    )  # fmt: skip
    LoopSchedule(tab, DT, 100, loops).advance(50)
    rows, m = np.zeros(4, dtype=np.int64), np.arange(4)
    out = np.empty((4, 2))
    loops["noise_loop"](loops["noise_streams"](tab.key, 2), tab.noise_std + 0.1, tab.first, tab.spacing, rows, m, out)
    call = re.compile(r"call [^@]*@\"?(llvm\.)?(log|log1p|exp|expm1|pow|sin|cos|tan|atan2?|erf)\b")
    assert compiled.CHANNEL_LOOPS.keys() == loops.keys()  # the engine compiles these same kernels
    for fn in (loops["fates_loop"], loops["noise_loop"]):
        irs = list(fn.inspect_llvm().values())
        assert irs and all("normal_scalar" in ir and "log_scalar" in ir for ir in irs)  # the draws' own IR
        for ir in irs:
            assert not call.search(ir), call.search(ir).group(0)
            assert "@llvm.fma" not in ir and "@llvm.fmuladd" not in ir and " contract " not in ir


# --------------------------------------------------------------------------- golden bits
def digest(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:32]


MODELS = {
    "constant": ChannelModel(delay=Delay("constant", value=0.0035)),
    "uniform": ChannelModel(delay=Delay("uniform", low=0.0, high=0.004), reorder=True),
    "normal": ChannelModel(delay=Delay("normal", mean=0.001, std=0.003), duplicate=0.2),
    "pareto": ChannelModel(delay=Delay("pareto", scale=0.001, shape=1.5, cap=0.02)),
    "empirical": ChannelModel(delay=Delay("empirical", samples=(0.0, 0.002, 0.0051))),
    "bernoulli": ChannelModel(loss=Loss("bernoulli", p=0.25), stale_after=0.004),
    "gilbert-elliott": ChannelModel(loss=Loss("gilbert-elliott", p=0.05, r=0.3, loss_bad=0.8, loss_good=0.01)),
    "noise": ChannelModel(noise_std=0.01),
}
GOLDEN = {
    "constant": "e0eb5bfe6a34ab3514ac7d32605ac7bc",
    "uniform": "fd85658944ad5f161de025a41074839c",
    "normal": "65a9210b3afa64366f2cd941af95b0e5",
    "pareto": "1fa00255a8347998848b2bb8311ec10a",
    "empirical": "5dd220417ab1f02f862efaa8e5f2e031",
    "bernoulli": "b2d4b7ef3d71763e8b766b418d1221e2",
    "gilbert-elliott": "cfa13ea5aae776b81d33a09ddda2e27b",
    "noise": "71edd30048f6bd360f725317c44cedd3",
}


def golden_of(name: str) -> str:
    model = MODELS[name]
    links = [link(model, seed=3), link(model, seed=4, src_period=3, src_offset=1), link(model, seed=5)]
    tab = link_table(links, DT)
    f = message_fates(tab, 0, 400, DT)
    sched = Schedule(tab, DT, 400)
    ch = sched.advance(400)
    noise = draw_noise(tab, np.repeat(np.arange(3), 50), np.tile(np.arange(0, 150, 3), 3), 3)
    return digest(f.offered, f.lost, f.delay, f.usable, f.duplicate, f.dup_delay, f.dup_usable, f.bad,
                  ch.held, ch.active, noise)  # fmt: skip


@pytest.mark.parametrize("name", list(MODELS))
def test_the_draws_fates_and_schedules_are_the_golden_bits(name):
    assert golden_of(name) == GOLDEN[name]


def test_a_link_carries_the_messages_of_its_sender_and_its_interval():
    assert message_steps(1, 0, 1) == (0, 1)
    assert message_steps(3, 1, 1) == (1, 3)
    assert message_steps(2, 1, 3) == (3, 6)  # odd steps that are multiples of 3
    assert message_steps(2, 0, 4) == (0, 4)
    assert message_steps(2, 1, 2) == (-1, 2)  # odd steps are never even: no message


def test_bind_without_a_wrapper_gives_the_same_draws():
    loops = bind()
    tab = link_table([link(MODELS["normal"]), link(MODELS["pareto"], seed=9)], DT)
    from agents.channel.loops import fates_from_loop, loop_columns

    a = message_fates(tab, 5, 200, DT)
    with np.errstate(over="ignore"):  # SplitMix64 wraps on purpose; numpy's scalars warn of it
        b = fates_from_loop(loops["fates_loop"], loop_columns(tab), tab, 5, 200, DT)
    assert np.array_equal(a.delay, b.delay) and np.array_equal(a.dup_delay, b.dup_delay)


@pytest.mark.skipif(os.environ.get("HETDAT_EMULATED_CPU") == "1", reason="this is the emulated run itself")
def test_the_same_bits_on_an_emulated_older_cpu(tmp_path):
    """This file, the channel's equivalences and the golden runs again, without numpy's AVX2 and AVX-512 paths
    and with numba compiling for a generic CPU: a result that depends on the CPU fails here."""
    env = {
        **os.environ,
        "HETDAT_EMULATED_CPU": "1",
        "NPY_DISABLE_CPU_FEATURES": "AVX512_SPR AVX512_ICL X86_V4 X86_V3",
        "NUMBA_CPU_NAME": "generic",
        "NUMBA_CACHE_DIR": str(tmp_path / "numba"),
    }
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/test_exact_draws.py",
         "tests/test_channel.py", "tests/test_golden_runs.py", "-k", "not emulated"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]


def test_the_compiled_delay_bins_equal_numpys_at_every_edge():
    from agents.channel.counts import EDGES, HIST_BINS, delay_bins
    from sim.engine.compiled import CHANNEL_LOOPS

    edges = EDGES[:-1]
    d = np.concatenate([
        [0.0, 1e-12, 1e-6, 1e9],
        edges, np.nextafter(edges, 0.0), np.nextafter(edges, np.inf),
        np.random.default_rng(4).random(10_000) * 0.2,
    ])  # fmt: skip
    padded = np.concatenate([edges, np.full(512 - len(edges), np.inf)])
    out = np.empty(len(d), dtype=np.int64)
    CHANNEL_LOOPS["delay_bins_loop"](padded, d, out)
    assert np.array_equal(out, delay_bins(d))
    assert delay_bins(np.array([edges[0]]))[0] == 2 and delay_bins(np.array([1e9]))[0] == HIST_BINS - 1


def test_a_delay_of_a_whole_decade_opens_its_bin():
    from agents.channel.counts import EDGES, delay_bins

    assert [EDGES[k * 50 - 1] for k in range(1, 9)] == [1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0]
    assert delay_bins(np.array([1e-3, np.nextafter(1e-3, 0.0)])).tolist() == [151, 150]


def test_a_delay_beyond_any_run_never_arrives_in_either_form():
    from sim.engine.compiled import CHANNEL_LOOPS

    # A Pareto tail without a cap reaches 1e24 s and beyond (and inf where exp overflows).
    heavy, heavier = (ChannelModel(delay=Delay("pareto", scale=1e-3, shape=a, cap=math.inf)) for a in (0.2, 0.02))
    tab = link_table([link(heavy), link(heavier, seed=8)], DT)
    with np.errstate(over="ignore"):
        ref, loop = Schedule(tab, DT, 20_000), LoopSchedule(tab, DT, 20_000, CHANNEL_LOOPS)
        a, b = ref.advance(20_000), loop.advance(20_000)
    assert np.array_equal(a.held, b.held) and np.array_equal(a.active, b.active)
    for name in ("offered", "delivered", "delay_max", "delay_hist"):
        assert np.array_equal(getattr(ref.counts, name), getattr(loop.counts, name)), name
    assert (ref.counts.delivered < ref.counts.offered).all()  # the far-late copies are not delivered
    d = np.array([math.inf, 1e300])
    out = np.empty(2, dtype=np.int64)
    CHANNEL_LOOPS["delay_bins_loop"](np.concatenate([EDGES_INNER, np.full(512 - len(EDGES_INNER), np.inf)]), d, out)
    assert out.tolist() == delay_bins_of(d).tolist() == [451, 451]


def test_exp_overflows_and_underflows_alike_in_every_form():
    from sim.engine.compiled import CHANNEL_LOOPS

    x = np.array([709.78, 709.79, 710.0, 1e5, 1e300, -745.0, -745.2, -1e5, -1e300])
    jitted = np.array([CHANNEL_LOOPS["exp_scalar"](v) for v in x])
    plain = np.array([exact.exp_scalar(v) for v in x])
    assert np.array_equal(exact.exp_array(x), plain) and np.array_equal(jitted, plain)
    assert plain[1:5].tolist() == [math.inf] * 4 and plain[6:].tolist() == [0.0] * 3


def test_a_realtime_clocks_jitter_is_the_exact_normal_in_any_chunking():
    from agents.node.realtime import ClockJitter

    jitter = ClockJitter(seed=3, agent_id=2, std=0.001, chunk=7)
    whole = ClockJitter(seed=3, agent_id=2, std=0.001).draw(0, N_KS)
    assert [jitter(k) for k in range(50)] == whole[:50].tolist()
    assert abs(whole.mean()) < 5 * 0.001 / math.sqrt(N_KS) and abs(whole.std() / 0.001 - 1.0) < 0.01
    assert ks_statistic(whole / 0.001, phi) < KS_CRITICAL
