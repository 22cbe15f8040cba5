"""The impairment models: each against its definition, draws independent of order, the hold schedule by hand."""

from __future__ import annotations

import math
import types

import numpy as np
import pytest

from agents.channel.counts import LinkCounts, delay_histogram, histogram_quantile
from agents.channel.draws import draw_delays, draw_noise
from agents.channel.fates import message_fates
from agents.channel.models import IDEAL, ChannelModel, Delay, Link, Loss
from agents.channel.schedule import Schedule
from agents.channel.streams import uniforms
from agents.channel.table import link_table

N_DRAWS = 200_000
DT = 1e-3


def one_link(model: ChannelModel, seed: int = 0, **kw: int) -> Link:
    return Link("comm", 1, 2, model, seed, **kw)


def delays(delay: Delay, n: int = N_DRAWS, seed: int = 0) -> np.ndarray:
    tab = link_table([one_link(ChannelModel(delay=delay), seed)], DT)
    return draw_delays(tab, np.arange(n))[0]


def close(sample: np.ndarray, expected: float, sigma: float, k: float = 5.0) -> None:
    """The sample mean lies within k standard errors of ``expected``."""
    se = sigma / math.sqrt(len(sample))
    assert abs(sample.mean() - expected) < k * se, (sample.mean(), expected, se)


# --------------------------------------------------------------------------- delays
def test_constant_delay_is_its_value():
    d = delays(Delay("constant", value=0.013), 1000)
    assert (d == 0.013).all()


def test_uniform_delay_mean_and_spread():
    lo, hi = 0.002, 0.010
    d = delays(Delay("uniform", low=lo, high=hi))
    assert d.min() >= lo and d.max() <= hi
    sd = (hi - lo) / math.sqrt(12)
    close(d, (lo + hi) / 2, sd)
    assert abs(d.std() - sd) < 0.01 * sd


@pytest.mark.parametrize("mean,std", [(0.02, 0.005), (0.0, 0.01), (0.005, 0.01)])
def test_normal_delay_is_truncated_at_zero_with_the_truncated_moments(mean, std):
    d = delays(Delay("normal", mean=mean, std=std))
    assert d.min() >= 0
    a = -mean / std
    phi = math.exp(-a * a / 2) / math.sqrt(2 * math.pi)
    Z = 1 - 0.5 * (1 + math.erf(a / math.sqrt(2)))
    t_mean = mean + std * phi / Z
    t_var = std**2 * (1 + a * phi / Z - (phi / Z) ** 2)
    close(d, t_mean, math.sqrt(t_var))
    assert abs(d.var() - t_var) < 0.02 * t_var


def test_pareto_delay_mean_and_cap():
    scale, shape = 0.002, 3.0
    d = delays(Delay("pareto", scale=scale, shape=shape))
    assert d.min() >= scale
    mean = shape * scale / (shape - 1)
    sd = scale / (shape - 1) * math.sqrt(shape / (shape - 2))
    close(d, mean, sd, k=8.0)  # a heavy tail: the sample mean converges slowly
    capped = delays(Delay("pareto", scale=scale, shape=1.5, cap=0.004))
    assert capped.max() == 0.004 and capped.min() >= scale


def test_empirical_delay_draws_its_samples_evenly():
    samples = (0.001, 0.004, 0.009)
    d = delays(Delay("empirical", samples=samples))
    values, counts = np.unique(d, return_counts=True)
    assert tuple(values) == samples
    p = counts / len(d)
    assert np.all(np.abs(p - 1 / 3) < 5 * math.sqrt(2 / 9 / len(d)))


# --------------------------------------------------------------------------- losses
def schedule_counts(model: ChannelModel, n: int = N_DRAWS, seed: int = 0) -> tuple[Schedule, LinkCounts]:
    s = Schedule(link_table([one_link(model, seed)], DT), DT, n)
    s.advance(n)
    return s, s.counts


def test_bernoulli_loss_rate():
    _, c = schedule_counts(ChannelModel(loss=Loss("bernoulli", p=0.2)))
    rate = c.lost[0] / c.offered[0]
    assert abs(rate - 0.2) < 5 * math.sqrt(0.2 * 0.8 / N_DRAWS)


@pytest.mark.parametrize("p,r,lb,lg", [(0.01, 0.3, 1.0, 0.0), (0.05, 0.2, 0.8, 0.02)])
def test_gilbert_elliott_long_run_loss_rate(p, r, lb, lg):
    loss = Loss("gilbert-elliott", p=p, r=r, loss_bad=lb, loss_good=lg)
    _, c = schedule_counts(ChannelModel(loss=loss), n=400_000)
    rate = c.lost[0] / c.offered[0]
    expected = p / (p + r) * lb + r / (p + r) * lg
    assert loss.rate == pytest.approx(expected)
    # Bursts make the count's variance larger than a binomial's; 10 % of the rate is about 6 sigma here.
    assert abs(rate - expected) < 0.1 * expected


def test_gilbert_elliott_mean_burst_length_is_one_over_r():
    r = 0.25
    tab = link_table([one_link(ChannelModel(loss=Loss("gilbert-elliott", p=0.02, r=r)))], DT)
    s = Schedule(tab, DT, N_DRAWS)
    ch = s.advance(N_DRAWS)
    # With no delay the held message is the newest one delivered: a loss burst is a run of steps
    # at which the held message does not advance.
    lost = np.r_[False, ch.held[0, 1:] == ch.held[0, :-1], False]
    starts = np.flatnonzero(lost[1:] & ~lost[:-1])
    ends = np.flatnonzero(~lost[1:] & lost[:-1])
    bursts = ends - starts
    close(bursts.astype(float), 1 / r, math.sqrt(1 - r) / r)
    assert bursts.sum() == s.counts.lost[0]


# --------------------------------------------------------------------------- counter-based
def test_draws_do_not_depend_on_order_or_batching():
    tab = link_table([one_link(ChannelModel(delay=Delay("normal", mean=0.01, std=0.01)), seed=7)], DT)
    m = np.arange(5000)
    all_at_once = draw_delays(tab, m)[0]
    one_at_a_time = np.array([draw_delays(tab, np.array([k]))[0, 0] for k in m[::-1]])[::-1]
    assert np.array_equal(all_at_once, one_at_a_time)
    u_all = uniforms(tab.key[:, None], 3, m[None, :])[0]
    u_one = np.array([uniforms(tab.key, 3, np.array([k]))[0] for k in m])
    assert np.array_equal(u_all, u_one)


def test_same_seed_same_draws_other_seed_differs():
    model = ChannelModel(delay=Delay("uniform", low=0.0, high=0.01), loss=Loss("bernoulli", p=0.3))
    a, b, c = (draw_delays(link_table([one_link(model, seed)], DT), np.arange(100))[0] for seed in (1, 1, 2))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_each_link_and_channel_has_its_own_stream():
    model = ChannelModel(delay=Delay("uniform", low=0.0, high=0.01))
    links = [Link("comm", 1, 2, model), Link("comm", 2, 1, model), Link("sensing", 1, 2, model)]
    d = draw_delays(link_table(links, DT), np.arange(100))
    assert not np.array_equal(d[0], d[1]) and not np.array_equal(d[0], d[2])


def test_noise_is_gaussian_with_its_std_and_independent_of_batching():
    std = 0.3
    tab = link_table([Link("sensing", 1, 2, ChannelModel(noise_std=std))], DT)
    m = np.arange(N_DRAWS)
    n = draw_noise(tab, np.zeros(N_DRAWS, dtype=np.int64), m, 3)
    for c in range(3):
        close(n[:, c], 0.0, std)
        assert abs(n[:, c].std() - std) < 0.01 * std
    assert abs(np.corrcoef(n[:, 0], n[:, 1])[0, 1]) < 5 / math.sqrt(N_DRAWS)
    single = draw_noise(tab, np.array([0]), np.array([12345]), 3)
    assert np.array_equal(single[0], n[12345])


def impaired_links() -> list[Link]:
    model = ChannelModel(
        delay=Delay("normal", mean=0.003, std=0.004),
        loss=Loss("gilbert-elliott", p=0.02, r=0.3),
        duplicate=0.2,
        stale_after=0.02,
    )
    out = []
    for n, (j, i) in enumerate([(1, 2), (2, 1), (2, 3), (3, 2)]):
        out.append(Link("comm", j, i, ChannelModel(**{**model.__dict__, "reorder": n % 2 == 1}), 5, 1 + j % 3, j % 2))
    return out


def test_schedule_does_not_depend_on_chunk_length():
    tab = link_table(impaired_links(), DT)
    s1, s2 = Schedule(tab, DT, 20_000), Schedule(tab, DT, 20_000)
    c1 = [s1.advance(777) for _ in range(26)]
    c2 = [s2.advance(4096) for _ in range(5)]
    for attr in ("held", "active"):
        assert np.array_equal(
            np.concatenate([getattr(c, attr) for c in c1], 1), np.concatenate([getattr(c, attr) for c in c2], 1)
        )
    for f in LinkCounts.FIELDS:
        assert np.array_equal(getattr(s1.counts, f), getattr(s2.counts, f)), f
    assert np.array_equal(s1.stale_log_array(), s2.stale_log_array())
    assert s1.counts.stale_intervals.sum() > 0 and s1.counts.duplicated.sum() > 0


def test_schedule_counts_add_up():
    tab = link_table(impaired_links(), DT)
    s = Schedule(tab, DT, 20_000)
    s.advance(20_000)
    c = s.counts
    # Every offered message is lost, delivered, or still in flight when the run ends (at most the
    # longest delay's worth of steps; 0.003 + 6 x 0.004 s = 27 steps here).
    never = c.offered - c.lost - c.delivered
    assert (never >= 0).all() and (never <= 27).all()
    assert (s.in_flight() == 0).all()
    assert (c.discarded_old <= c.delivered + c.duplicated).all()
    assert (c.delay_hist.sum(axis=1) == c.delivered + c.duplicated).all()


# --------------------------------------------------------------------------- the hold, by hand
def held(model: ChannelModel, n: int = 12, **kw: int) -> tuple[np.ndarray, np.ndarray, Schedule]:
    s = Schedule(link_table([one_link(model, **kw)], DT), DT, n)
    ch = s.advance(n)
    return ch.held[0], ch.active[0], s


def test_constant_delay_holds_the_message_d_steps_old():
    h, a, _ = held(ChannelModel(delay=Delay("constant", value=0.003)))
    assert h.tolist() == [-1, -1, -1, 0, 1, 2, 3, 4, 5, 6, 7, 8]
    assert a.tolist() == [False] * 3 + [True] * 9


def test_a_delay_within_rounding_of_a_whole_step_is_that_step():
    h, _, _ = held(ChannelModel(delay=Delay("constant", value=0.02)), n=25)  # 0.02 / 1e-3 = 20.000000000000004
    assert h[20] == 0 and h[19] == -1


def test_sender_period_and_offset_hold_between_updates():
    h, _, s = held(ChannelModel(), src_period=3, src_offset=1)
    assert h.tolist() == [-1, 1, 1, 1, 4, 4, 4, 7, 7, 7, 10, 10]
    assert s.counts.offered[0] == 4


def test_sensing_every_k_steps():
    s = Schedule(link_table([Link("sensing", 1, 2, ChannelModel(every=4))], DT), DT, 10)
    assert s.advance(10).held[0].tolist() == [0, 0, 0, 0, 4, 4, 4, 4, 8, 8]


def test_stale_after_drops_old_data_and_logs_the_interval():
    # A sender that publishes every 5 steps with stale_after = 2 steps: fresh for 3 steps, stale for 2.
    h, a, s = held(ChannelModel(stale_after=0.002), n=12, src_period=5)
    assert h.tolist() == [0] * 5 + [5] * 5 + [10] * 2
    assert a.tolist() == [True, True, True, False, False] * 2 + [True, True]
    assert s.counts.stale_intervals[0] == 2 and s.counts.stale_steps[0] == 4
    assert s.stale_log_array().tolist() == [[0, 3, 5], [0, 8, 10]]


def test_reorder_holds_the_copy_that_came_last():
    # Message 0 is delayed 5 steps, the others 1 step (an empirical table of one value per step would
    # need more control; instead compare both modes on the same draws).
    model = ChannelModel(delay=Delay("uniform", low=0.0, high=0.006), duplicate=0.3)
    newest, _, s_new = held(model, n=400)
    came_last, _, s_last = held(ChannelModel(**{**model.__dict__, "reorder": True}), n=400)
    assert (np.diff(newest) >= 0).all()  # without reorder the held message never goes back
    assert (np.diff(came_last) < 0).any()  # with it, a late old copy replaces a newer one
    assert s_new.counts.discarded_old[0] > 0
    assert s_last.counts.discarded_old[0] < s_new.counts.discarded_old[0]


def test_delay_histogram_quantiles_within_a_bin():
    d = np.random.default_rng(0).exponential(0.01, 100_000)
    hist = delay_histogram(d)
    for q in (0.5, 0.99):
        exact = float(np.quantile(d, q))
        est = histogram_quantile(hist, q)
        assert est is not None and abs(est / exact - 1) < 0.047  # within a bin: 50 per decade
    assert histogram_quantile(delay_histogram(np.zeros(10)), 0.5) == 0.0
    assert histogram_quantile(np.zeros_like(hist), 0.5) is None


def _loop_links() -> list[Link]:
    """Rows of every delay kind, both loss models, duplicates, noise, sender periods and offsets, one ideal row.

    The constant delay is duplicated too: its copies take the delay's steps worked out once per row.
    """
    models = [
        ChannelModel(delay=Delay("normal", mean=0.02, std=0.005), loss=Loss("gilbert-elliott", p=0.01, r=0.3)),
        ChannelModel(delay=Delay("normal", mean=0.0, std=0.01), duplicate=0.3),
        ChannelModel(delay=Delay("uniform", low=0.001, high=0.03), loss=Loss("bernoulli", p=0.2)),
        ChannelModel(delay=Delay("pareto", scale=0.002, shape=1.5, cap=0.1), duplicate=0.5),
        ChannelModel(delay=Delay("empirical", samples=(0.0, 0.004, 0.011))),
        ChannelModel(delay=Delay("constant", value=0.005), loss=Loss("bernoulli", p=0.1), duplicate=0.2),
        ChannelModel(
            noise_std=0.01, every=3, loss=Loss("gilbert-elliott", p=0.05, r=0.2, loss_bad=0.9, loss_good=0.01)
        ),
    ]
    links = [
        Link("comm", 10 * n + i, 10 * n + i + 1, mo, seed=7, src_period=1 + n % 3, src_offset=n % 2)
        for n, mo in enumerate(models)
        for i in range(3)
    ]
    return [*links, Link("comm", 99, 98, IDEAL)]


@pytest.mark.parametrize("compiled_loop", [False, True])
def test_fates_loop_equals_message_fates(compiled_loop: bool) -> None:
    """The loop form of the draws (the engine compiles it) gives message_fates' and draw_noise's arrays exactly."""
    from agents.channel.loops import bind, fates_from_loop, loop_columns

    if compiled_loop:
        from sim.engine import compiled

        fates_fn, noise_fn, streams_fn = compiled.fates_loop, compiled.noise_loop, compiled.noise_streams
    else:
        plain = bind()
        fates_fn, noise_fn, streams_fn = plain["fates_loop"], plain["noise_loop"], plain["noise_streams"]
    tab = link_table(_loop_links(), 1e-3)
    cols = loop_columns(tab)
    bad_a = bad_b = None
    with np.errstate(over="ignore"):  # uncompiled, the hash overflows numpy scalars, as it is meant to
        for m0, K in ((0, 300), (300, 1), (301, 700)):
            a = message_fates(tab, m0, K, 1e-3, bad_a)
            b = fates_from_loop(fates_fn, cols, tab, m0, K, 1e-3, bad_b)
            for f in ("offered", "lost", "delay", "usable", "duplicate", "dup_delay", "dup_usable", "bad"):
                np.testing.assert_array_equal(getattr(b, f), getattr(a, f), err_msg=f"{f} from step {m0}")
            bad_a, bad_b = a.bad, b.bad
        assert a.lost.any() and a.duplicate.any() and (a.delay > 0).any()
        rows, m = np.arange(tab.n).repeat(40), np.tile(np.arange(40), tab.n)
        out = np.empty((len(rows), 3))
        noise_fn(streams_fn(tab.key, 3), tab.noise_std, tab.first, tab.spacing, rows, m, out)
    np.testing.assert_array_equal(out, draw_noise(tab, rows, m, 3))
    assert (out != 0).any()


@pytest.mark.parametrize("compiled_loop", [False, True])
def test_loop_schedule_equals_schedule_in_any_chunking(compiled_loop: bool) -> None:
    """LoopSchedule (the engine's, its loops compiled) holds the same messages and counts as Schedule (the agent's)."""
    from agents.channel.loops import bind
    from agents.channel.schedule import LoopSchedule

    if compiled_loop:
        from sim.engine import compiled

        loops = compiled.CHANNEL_LOOPS
    else:
        loops = bind()
    stale = [
        Link("comm", 50 + i, 60, ChannelModel(delay=Delay("uniform", low=0.0, high=0.05), stale_after=0.01,
                                              reorder=bool(i % 2), loss=Loss("bernoulli", p=0.5)), seed=3)
        for i in range(4)
    ]  # fmt: skip
    tab = link_table(_loop_links() + stale, DT)
    n_steps = 1500 if compiled_loop else 400
    a, b = Schedule(tab, DT, n_steps), LoopSchedule(tab, DT, n_steps, loops)
    with np.errstate(over="ignore"):  # uncompiled, the hash overflows numpy scalars, as it is meant to
        for K in (300, 1, 70, 2000):
            x, y = a.advance(K), b.advance(K)
            np.testing.assert_array_equal(y.held, x.held)
            np.testing.assert_array_equal(y.active, x.active)
            for f in LinkCounts.FIELDS:
                np.testing.assert_array_equal(getattr(b.counts, f), getattr(a.counts, f), err_msg=f)
            assert b.last_max_delay_steps == a.last_max_delay_steps
            np.testing.assert_array_equal(b.in_flight(), a.in_flight())
            assert b.max_delay_steps() == a.max_delay_steps()
    np.testing.assert_array_equal(b.stale_log_array(), a.stale_log_array())
    assert len(a.stale_log) > 0 and a.counts.discarded_old.sum() > 0 and a.counts.duplicated.sum() > 0


def test_loop_schedule_with_constant_delays_only_counts_as_schedule() -> None:
    """Constant delays only (the histogram bin of each row judged once): the same counts as Schedule's."""
    from agents.channel.schedule import LoopSchedule
    from sim.engine import compiled

    models = [
        ChannelModel(delay=Delay("constant", value=0.005), loss=Loss("bernoulli", p=0.1)),
        ChannelModel(delay=Delay("constant", value=0.0203), duplicate=0.3),
        ChannelModel(loss=Loss("bernoulli", p=0.3)),  # no delay, in a table with some
    ]
    tab = link_table([Link("comm", n, n + 1, mo, seed=5, src_period=1 + n) for n, mo in enumerate(models)], DT)
    a, b = Schedule(tab, DT, 900), LoopSchedule(tab, DT, 900, compiled.CHANNEL_LOOPS)
    for K in (250, 1, 700):
        x, y = a.advance(K), b.advance(K)
        np.testing.assert_array_equal(y.held, x.held)
        for f in LinkCounts.FIELDS:
            np.testing.assert_array_equal(getattr(b.counts, f), getattr(a.counts, f), err_msg=f)
    assert (a.counts.delay_hist[:, 1:].sum(axis=1) > 0).tolist() == [True, True, False]


def _names_read(code: types.CodeType) -> set[str]:
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            names |= _names_read(const)
    return names


class _Wrapped:
    """A stand-in for numba's dispatcher: what bind's ``wrap`` returns, holding the clone."""

    def __init__(self, fn: types.FunctionType) -> None:
        self.py_func = fn


@pytest.mark.parametrize("form", ["plain", "wrapped", "compiled"])
def test_bind_resolves_every_kernel_a_kernel_reads_to_its_clone(form: str) -> None:
    """The kernels live in several modules: every clone reads its callees' clones and its own module's constants."""
    from agents.channel.loops import KERNELS, bind

    if form == "compiled":
        from sim.engine import compiled

        bound = compiled.CHANNEL_LOOPS
    else:
        bound = bind(_Wrapped if form == "wrapped" else None)
    names = [fn.__name__ for fn in KERNELS]
    assert list(bound) == names and len(set(names)) == len(names)
    originals = {fn.__name__: fn for fn in KERNELS}
    for i, fn in enumerate(KERNELS):
        clone = bound[fn.__name__] if form == "plain" else bound[fn.__name__].py_func
        assert clone is not fn and clone.__code__ is fn.__code__
        env = clone.__globals__
        for name in _names_read(fn.__code__) & fn.__globals__.keys():
            value = fn.__globals__[name]
            if name in originals:
                assert env[name] is bound[name] and env[name] is not originals[name], (fn.__name__, name)
                assert names.index(name) < i, f"{fn.__name__} calls {name}, listed after it in KERNELS"
            else:
                assert not isinstance(value, types.FunctionType), f"{fn.__name__} calls {name}, not a kernel"
                assert env[name] is value, (fn.__name__, name)
