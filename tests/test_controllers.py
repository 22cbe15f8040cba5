"""Control laws of agents/model/controllers.py against hand-computed values, and the coupling's sum property.

Every expected number below was worked out by hand in the comment next to it (inputs are
chosen as short binary fractions so the arithmetic is exact or nearly so); the tests never
compute an expected value by calling the code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.model.controllers import (
    Switch,
    alg1_double,
    alg1_el_input,
    alg1_el_signals,
    alg1_euler_lagrange,
    alg1_single,
    alg2_double,
    alg2_el_input,
    alg2_el_signals,
    alg2_euler_lagrange,
    alg2_single,
    auto_eps,
    edge_coupling_terms,
    edge_gain,
    edge_gain_scalar,
    filter_derivative,
    filter_gain,
    node_coupling,
    theorem1_violations,
    theorem2_violations,
)
from agents.model.plants import PointMass, TwoLinkArm
from sim.scenario.graph import generate_graph

# Hand-computed values are exact up to a few roundings of short decimals.
TOL = {"rtol": 1e-13, "atol": 1e-13}

SGN = Switch("sgn")
SAT1 = Switch("sat", 1.0)


def a(*v: float) -> np.ndarray:
    return np.array(v, dtype=float)


# --------------------------------------------------------------------------- Switch
def test_sgn_values_and_sgn_of_zero_is_zero():
    # sgn(-2) = -1, sgn(0) = 0, sgn(3) = 1, sgn(-0.0) = 0
    out = SGN(a(-2.0, 0.0, 3.0, -0.0, 1e-300))
    np.testing.assert_array_equal(out, a(-1.0, 0.0, 1.0, 0.0, 1.0))


def test_sat_is_clip_of_z_over_eps():
    # eps = 0.5: z / eps = [-4, -0.5, 0, 0.2, 1, 6] -> clip to [-1, 1] = [-1, -0.5, 0, 0.2, 1, 1]
    sw = Switch("sat", 0.5)
    out = sw(a(-2.0, -0.25, 0.0, 0.1, 0.5, 3.0))
    np.testing.assert_allclose(out, a(-1.0, -0.5, 0.0, 0.2, 1.0, 1.0), **TOL)


def test_switch_keeps_shape_of_a_stack():
    z = np.arange(-6.0, 6.0).reshape(3, 2, 2)
    assert SGN(z).shape == (3, 2, 2)
    assert Switch("sat", 2.0)(z).shape == (3, 2, 2)


@pytest.mark.parametrize(("kind", "eps"), [("tanh", 1.0), ("sat", 0.0), ("sat", -1.0), ("sat", float("nan"))])
def test_switch_rejects_bad_kind_or_width(kind, eps):
    with pytest.raises(ValueError, match="sign|eps"):
        Switch(kind, eps)


@settings(max_examples=200, deadline=None)
@given(
    z=st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=1, max_size=8),
    eps=st.floats(1e-6, 1e3),
    kind=st.sampled_from(["sgn", "sat"]),
)
def test_switch_is_exactly_odd(z, eps, kind):
    sw = Switch(kind, eps)
    zz = np.array(z)
    np.testing.assert_array_equal(sw(-zz), -sw(zz))
    assert np.all(np.abs(sw(zz)) <= 1.0)


# --------------------------------------------------------------------------- Algorithm 1
def test_alg1_single_sgn_and_sat():
    x, e, r, vr = a(1.0, 2.0), a(0.5, -0.3), a(0.5, 1.0), a(0.2, -0.1)
    # sgn: -3 sgn(e) = [-3, 3]; -(x - r) = [-0.5, -1]; + vr = [0.2, -0.1]  ->  [-3.3, 1.9]
    np.testing.assert_allclose(alg1_single(x, e, r, vr, 3.0, SGN), a(-3.3, 1.9), **TOL)
    # sat eps=1: -3 * [0.5, -0.3] = [-1.5, 0.9]; -> [-1.5 - 0.5 + 0.2, 0.9 - 1 - 0.1] = [-1.8, -0.2]
    np.testing.assert_allclose(alg1_single(x, e, r, vr, 3.0, SAT1), a(-1.8, -0.2), **TOL)


def test_alg1_single_zero_error_gives_no_switching_term():
    # e = 0 -> sgn(e) = 0, so u = -(x - r) + vr = -[1, 1] + [0.5, 0.5] = [-0.5, -0.5]
    u = alg1_single(a(1.0, 1.0), a(0.0, 0.0), a(0.0, 0.0), a(0.5, 0.5), 100.0, SGN)
    np.testing.assert_allclose(u, a(-0.5, -0.5), **TOL)


# Shared worked example for the double-integrator and EL laws of Algorithm 1.
X, V = a(1.0, 2.0), a(0.5, -1.0)
E = a(0.5, -0.25)
R, VR, AR = a(0.0, 1.0), a(1.0, 0.0), a(0.5, 2.0)


def test_alg1_double_sgn_and_sat():
    # beta = 2, sgn: -2 sgn(e) = [-2, 2]; -e = [-0.5, 0.25]; -(x - r) = [-1, -1];
    # -2 (v - vr) = -2 [-0.5, -1] = [1, 2]; + ar = [0.5, 2]
    # -> [-2 - 0.5 - 1 + 1 + 0.5, 2 + 0.25 - 1 + 2 + 2] = [-2, 5.25]
    np.testing.assert_allclose(alg1_double(X, V, E, R, VR, AR, 2.0, SGN), a(-2.0, 5.25), **TOL)
    # sat eps=1: -2 [0.5, -0.25] = [-1, 0.5] -> [-1 - 0.5 - 1 + 1 + 0.5, 0.5 + 0.25 - 1 + 2 + 2] = [-1, 3.75]
    np.testing.assert_allclose(alg1_double(X, V, E, R, VR, AR, 2.0, SAT1), a(-1.0, 3.75), **TOL)


def test_alg1_euler_lagrange_point_mass_sgn():
    th = a(2.0, 0.5)
    # nu  = -2 sgn(e) - (x - r) + vr = [-2, 2] + [-1, -1] + [1, 0] = [-2, 1]
    # ups = -(v - vr) + ar = [0.5, 1] + [0.5, 2] = [1, 3]
    # s   = v - nu = [0.5 + 2, -1 - 1] = [2.5, -2]
    # Y th = ups * 2 + nu * 0.5 = [2 - 1, 6 + 0.5] = [1, 6.5]
    # u = [1, 6.5] - 3 [2.5, -2] - e = [1 - 7.5 - 0.5, 6.5 + 6 + 0.25] = [-7, 12.75]
    # theta_hat' = -Y^T s = -[ups . s, nu . s] = -[2.5 - 6, -5 - 2] = [3.5, 7]
    u, thd = alg1_euler_lagrange(X, V, E, R, VR, AR, th, 2.0, 3.0, SGN, PointMass(1.0, 0.5))
    np.testing.assert_allclose(u, a(-7.0, 12.75), **TOL)
    np.testing.assert_allclose(thd, a(3.5, 7.0), **TOL)


def test_alg1_euler_lagrange_point_mass_sat():
    th = a(2.0, 0.5)
    # sat eps=1: -2 sat(e) = [-1, 0.5]; nu = [-1, 0.5] + [-1, -1] + [1, 0] = [-1, -0.5]
    # ups = [1, 3]; s = v - nu = [1.5, -0.5]
    # Y th = [2 - 0.5, 6 - 0.25] = [1.5, 5.75]; u = [1.5 - 4.5 - 0.5, 5.75 + 1.5 + 0.25] = [-3.5, 7.5]
    # theta_hat' = -[1.5 - 1.5, -1.5 + 0.25] = [0, 1.25]
    u, thd = alg1_euler_lagrange(X, V, E, R, VR, AR, th, 2.0, 3.0, SAT1, PointMass(1.0, 0.5))
    np.testing.assert_allclose(u, a(-3.5, 7.5), **TOL)
    np.testing.assert_allclose(thd, a(0.0, 1.25), **TOL)


def test_alg1_euler_lagrange_does_not_use_the_true_parameters():
    args = (X, V, E, R, VR, AR, a(2.0, 0.5), 2.0, 3.0, SGN)
    u1, t1 = alg1_euler_lagrange(*args, PointMass(1.0, 0.5))
    u2, t2 = alg1_euler_lagrange(*args, PointMass(7.0, 9.0))
    np.testing.assert_array_equal(u1, u2)
    np.testing.assert_array_equal(t1, t2)


def test_alg1_euler_lagrange_two_link_arm_at_zero_angles():
    # x = [0, 0]: cos = 1, sin = 0, so with g0 = 10 the regressor is
    #   Y(chi, psi) = [[c1, 2 c1 + c2, c2, 10, 10], [0, c1, c1 + c2, 0, 10]]  (chi = [c1, c2]).
    x, v = a(0.0, 0.0), a(1.0, -1.0)
    e, r, vr, ar = a(0.5, -0.5), a(0.0, 0.0), a(0.0, 0.0), a(0.0, 1.0)
    th = a(1.0, 0.0, 0.0, 0.0, 0.5)
    # nu = -1 sgn(e) - (x - r) + vr = [-1, 1]; ups = -(v - vr) + ar = [-1, 2]; s = v - nu = [2, -2]
    # Y(ups) = [[-1, 0, 2, 10, 10], [0, -1, 1, 0, 10]]
    # Y th = [-1 + 5, 0 + 5] = [4, 5]; u = [4, 5] - 2 [2, -2] - e = [4 - 4 - 0.5, 5 + 4 + 0.5] = [-0.5, 9.5]
    # Y^T s = [-2, 0 + 2, 4 - 2, 20, 20 - 20] = [-2, 2, 2, 20, 0]; theta_hat' = [2, -2, -2, -20, 0]
    u, thd = alg1_euler_lagrange(x, v, e, r, vr, ar, th, 1.0, 2.0, SGN, TwoLinkArm(g0=10.0))
    np.testing.assert_allclose(u, a(-0.5, 9.5), **TOL)
    np.testing.assert_allclose(thd, a(2.0, -2.0, -2.0, -20.0, 0.0), **TOL)


# --------------------------------------------------------------------------- Algorithm 2
def test_filter_gain_uses_one_norms():
    # |r|_1 = 1 + 2 = 3, |vr|_1 = 0.5 + 0.25 = 0.75, |ar|_1 = 3 + 1 = 4
    # beta = 2 * 3 + 2 * 0.75 + 4 + 0.5 = 12  (with 2-norms it would be 2 sqrt5 + ... != 12)
    b = filter_gain(a(1.0, -2.0), a(-0.5, 0.25), a(3.0, -1.0), 2.0, 0.5)
    assert b.shape == (1,)
    np.testing.assert_allclose(b, a(12.0), **TOL)


def test_filter_gain_on_a_stack_with_per_agent_eta():
    r = np.array([[1.0, -2.0], [0.0, 0.0]])
    vr = np.array([[-0.5, 0.25], [0.0, 0.0]])
    ar = np.array([[3.0, -1.0], [0.0, 0.0]])
    eta = np.array([[2.0], [5.0]])
    # agent 0 as above: 12; agent 1: all zero, so beta = gamma = 0.5
    b = filter_gain(r, vr, ar, eta, 0.5)
    assert b.shape == (2, 1)
    np.testing.assert_allclose(b, np.array([[12.0], [0.5]]), **TOL)


def test_edge_gain_is_symmetric_max():
    bi, bj = a(2.0, 7.0), a(3.0, 1.0)
    np.testing.assert_array_equal(edge_gain(bi, bj), a(3.0, 7.0))
    np.testing.assert_array_equal(edge_gain(bj, bi), a(3.0, 7.0))


@pytest.mark.parametrize(
    ("bi", "bj"), [(2.0, 3.0), (3.0, 2.0), (4.0, 4.0), (math.nan, 1.0), (1.0, math.nan), (math.inf, 1.0)]
)
def test_edge_gain_scalar_is_np_maximum_of_two_floats(bi, bj):
    got, want = edge_gain_scalar(bi, bj), float(np.maximum(bi, bj))
    assert type(got) is float
    assert got == want or (math.isnan(got) and math.isnan(want))


@settings(max_examples=200, deadline=None)
@given(data=st.data(), sign=st.sampled_from(["sgn", "sat"]))
def test_el_laws_on_floats_component_by_component_equal_the_array_laws(data, sign):
    # An agent with a point mass calls the signals and input laws on one component's floats,
    # and the plant's float methods for the rest; that must be the array law to the bit.
    xs = [data.draw(st.lists(st.floats(-20.0, 20.0), min_size=2, max_size=2)) for _ in range(6)]
    th = data.draw(st.lists(st.floats(0.1, 5.0), min_size=2, max_size=2))
    sw = Switch(sign, 0.3)
    ssw = sw.scalar()
    pm = PointMass(1.3, 0.4)
    x, v, e, r, vr, ar = (np.array(c) for c in xs)
    u_a, thd_a = alg1_euler_lagrange(x, v, e, r, vr, ar, np.array(th), 2.5, 3.0, sw, pm)
    ups, nu, s = (list(c) for c in zip(*[alg1_el_signals(*c, 2.5, ssw) for c in zip(*xs, strict=True)], strict=True))
    u = [alg1_el_input(*c, 3.0) for c in zip(pm.Y_theta_floats(ups, nu, th), s, xs[2], strict=True)]
    assert u == u_a.tolist()
    assert [-c for c in pm.Yt_s_floats(ups, nu, s)] == thd_a.tolist()
    p, q, qd = vr, ar, e  # three more vectors, none of them x or v
    u_a, thd_a = alg2_euler_lagrange(x, v, p, q, qd, np.array(th), 2.0, 3.0, pm)
    cols = zip(xs[0], xs[1], xs[4], xs[5], xs[2], strict=True)
    s, chi, psi = (list(c) for c in zip(*[alg2_el_signals(*c, 2.0) for c in cols], strict=True))
    assert [alg2_el_input(*c, 3.0) for c in zip(pm.Y_theta_floats(chi, psi, th), s, strict=True)] == u_a.tolist()
    assert [-c for c in pm.Yt_s_floats(chi, psi, s)] == thd_a.tolist()


def test_node_coupling_values():
    dz = a(0.5, -2.0, 0.0)
    # beta = 3: 3 sgn(dz) = [3, -3, 0]; sat eps=1: 3 clip(dz) = [1.5, -3, 0]
    np.testing.assert_allclose(node_coupling(dz, 3.0, SGN), a(3.0, -3.0, 0.0), **TOL)
    np.testing.assert_allclose(node_coupling(dz, 3.0, SAT1), a(1.5, -3.0, 0.0), **TOL)


def test_edge_coupling_terms_values():
    # beta_ij = 4, eps = 0.4: dz / eps = [0.5, -0.25] -> 4 * [0.5, -0.25] = [2, -1]; sgn: [4, -4]
    dz = a(0.2, -0.1)
    np.testing.assert_allclose(edge_coupling_terms(dz, 4.0, Switch("sat", 0.4)), a(2.0, -1.0), **TOL)
    np.testing.assert_allclose(edge_coupling_terms(dz, 4.0, SGN), a(4.0, -4.0), **TOL)


def test_filter_derivative_values():
    p, q, c = a(1.0, 2.0), a(0.5, -1.0), a(3.0, -3.0)
    r, vr, ar = a(0.0, 1.0), a(1.0, 0.0), a(0.5, 2.0)
    # p' = q = [0.5, -1]
    # q' = -c - 2 (p - r) - 2 (q - vr) + ar = [-3, 3] - 2 [1, 1] - 2 [-0.5, -1] + [0.5, 2]
    #    = [-3 - 2 + 1 + 0.5, 3 - 2 + 2 + 2] = [-3.5, 5]
    pd, qd = filter_derivative(p, q, c, r, vr, ar, 2.0)
    np.testing.assert_allclose(pd, a(0.5, -1.0), **TOL)
    np.testing.assert_allclose(qd, a(-3.5, 5.0), **TOL)


def test_alg2_single_sgn_and_sat():
    x, p, q = a(1.0, 2.0), a(0.5, 2.0), a(0.25, -1.0)
    # x - p = [0.5, 0]: sgn = [1, 0] -> u = -3 [1, 0] + q = [-2.75, -1]
    np.testing.assert_allclose(alg2_single(x, p, q, 3.0, SGN), a(-2.75, -1.0), **TOL)
    # sat eps=1: [0.5, 0] -> u = [-1.5 + 0.25, -1] = [-1.25, -1]
    np.testing.assert_allclose(alg2_single(x, p, q, 3.0, SAT1), a(-1.25, -1.0), **TOL)


# Shared worked example for Algorithm 2's double and EL laws.
P2, Q2, QD2 = a(0.5, 2.5), a(1.0, 0.0), a(0.25, -0.5)


def test_alg2_double_sgn_and_sat():
    # ex = x - p = [0.5, -0.5]; ev = v - q = [-0.5, -1]; ex + ev = [0, -1.5]
    # sgn: -3 [0, -1] - 3 ex - 3 ev + q' = [0, 3] + [-1.5, 1.5] + [1.5, 3] + [0.25, -0.5] = [0.25, 7]
    np.testing.assert_allclose(alg2_double(X, V, P2, Q2, QD2, 3.0, SGN), a(0.25, 7.0), **TOL)
    # sat eps=2: clip([0, -0.75]) -> -3 * = [0, 2.25] -> [0.25, 2.25 + 1.5 + 3 - 0.5] = [0.25, 6.25]
    np.testing.assert_allclose(alg2_double(X, V, P2, Q2, QD2, 3.0, Switch("sat", 2.0)), a(0.25, 6.25), **TOL)


def test_alg2_euler_lagrange_point_mass():
    th = a(2.0, 0.5)
    # mu = 2, alpha = 3
    # s   = 2 (x - p) + (v - q) = [1, -1] + [-0.5, -1] = [0.5, -2]
    # chi = 2 (q - v) + q' = [1, 2] + [0.25, -0.5] = [1.25, 1.5]
    # psi = 2 (p - x) + q = [-1, 1] + [1, 0] = [0, 1]
    # Y th = 2 chi + 0.5 psi = [2.5, 3.5]; u = [2.5, 3.5] - 3 [0.5, -2] = [1, 9.5]
    # theta_hat' = -[chi . s, psi . s] = -[0.625 - 3, -2] = [2.375, 2]
    u, thd = alg2_euler_lagrange(X, V, P2, Q2, QD2, th, 2.0, 3.0, PointMass(1.0, 0.5))
    np.testing.assert_allclose(u, a(1.0, 9.5), **TOL)
    np.testing.assert_allclose(thd, a(2.375, 2.0), **TOL)


def test_alg2_euler_lagrange_two_link_arm_at_zero_angles():
    # x = [0, 0], g0 = 10: Y(chi, psi) = [[c1, 2 c1 + c2, c2, 10, 10], [0, c1, c1 + c2, 0, 10]]
    x, v = a(0.0, 0.0), a(1.0, 0.0)
    p, q, qd = a(0.5, 0.0), a(0.0, 1.0), a(0.0, 0.0)
    th = a(0.0, 1.0, 0.0, 0.0, 0.0)
    # mu = 1, alpha = 1: s = (x - p) + (v - q) = [-0.5, 0] + [1, -1] = [0.5, -1]
    # chi = (q - v) + q' = [-1, 1]; psi irrelevant at sin = 0
    # Y(chi) = [[-1, -1, 1, 10, 10], [0, -1, 0, 0, 10]]; Y th = [-1, -1]
    # u = [-1, -1] - [0.5, -1] = [-1.5, 0]
    # Y^T s = [-0.5, -0.5 + 1, 0.5, 5, 5 - 10] = [-0.5, 0.5, 0.5, 5, -5]; theta_hat' = [0.5, -0.5, -0.5, -5, 5]
    u, thd = alg2_euler_lagrange(x, v, p, q, qd, th, 1.0, 1.0, TwoLinkArm(g0=10.0))
    np.testing.assert_allclose(u, a(-1.5, 0.0), **TOL)
    np.testing.assert_allclose(thd, a(0.5, -0.5, -0.5, -5.0, 5.0), **TOL)


# --------------------------------------------------------------------------- stacks = one agent at a time
def test_laws_on_a_stack_with_per_agent_gains_equal_one_agent_results():
    rng = np.random.default_rng(7)
    B, p = 5, 3
    x, v, e, r, vr, ar, pp, q, qd = (rng.normal(size=(B, p)) for _ in range(9))
    beta = rng.uniform(1, 5, size=(B, 1))
    alpha = rng.uniform(1, 5, size=(B, 1))
    th = rng.normal(size=(B, 2))
    plant = PointMass(m=rng.uniform(1, 2, B), c=rng.uniform(0, 1, B))
    sw = Switch("sat", 0.3)
    u1 = alg1_single(x, e, r, vr, beta, sw)
    u2 = alg1_double(x, v, e, r, vr, ar, beta, sw)
    u3, t3 = alg1_euler_lagrange(x, v, e, r, vr, ar, th, beta, alpha, sw, plant)
    u4 = alg2_single(x, pp, q, beta, sw)
    u5 = alg2_double(x, v, pp, q, qd, beta, sw)
    u6, t6 = alg2_euler_lagrange(x, v, pp, q, qd, th, beta, alpha, plant)
    fg = filter_gain(r, vr, ar, beta, alpha)
    for b in range(B):
        one = PointMass(plant.m[b], plant.c[b])
        np.testing.assert_allclose(u1[b], alg1_single(x[b], e[b], r[b], vr[b], beta[b], sw), **TOL)
        np.testing.assert_allclose(u2[b], alg1_double(x[b], v[b], e[b], r[b], vr[b], ar[b], beta[b], sw), **TOL)
        uu, tt = alg1_euler_lagrange(x[b], v[b], e[b], r[b], vr[b], ar[b], th[b], beta[b], alpha[b], sw, one)
        np.testing.assert_allclose(u3[b], uu, **TOL)
        np.testing.assert_allclose(t3[b], tt, **TOL)
        np.testing.assert_allclose(u4[b], alg2_single(x[b], pp[b], q[b], beta[b], sw), **TOL)
        np.testing.assert_allclose(u5[b], alg2_double(x[b], v[b], pp[b], q[b], qd[b], beta[b], sw), **TOL)
        uu, tt = alg2_euler_lagrange(x[b], v[b], pp[b], q[b], qd[b], th[b], beta[b], alpha[b], one)
        np.testing.assert_allclose(u6[b], uu, **TOL)
        np.testing.assert_allclose(t6[b], tt, **TOL)
        np.testing.assert_allclose(fg[b], filter_gain(r[b], vr[b], ar[b], beta[b], alpha[b]), **TOL)


# --------------------------------------------------------------------------- sum preservation
def _edge_terms(edges, z, beta, sw):
    """Return {(i, j): term} for both directions of every edge."""
    out = {}
    for i, j in edges:
        bij = edge_gain(beta[i : i + 1], beta[j : j + 1])
        out[(i, j)] = edge_coupling_terms(z[i] - z[j], bij, sw)
        out[(j, i)] = edge_coupling_terms(z[j] - z[i], edge_gain(beta[j : j + 1], beta[i : i + 1]), sw)
    return out


@st.composite
def coupled_team(draw):
    n = draw(st.integers(2, 12))
    mean_degree = draw(st.floats(1.0, n - 1.0))
    seed = draw(st.integers(0, 2**31 - 1))
    p = draw(st.integers(1, 3))
    z = np.array(draw(st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=n * p, max_size=n * p)))
    beta = np.array(draw(st.lists(st.floats(1e-3, 1e3), min_size=n, max_size=n)))
    kind = draw(st.sampled_from(["sgn", "sat"]))
    eps = draw(st.floats(1e-3, 10.0))
    return n, generate_graph("random", n, mean_degree, seed), z.reshape(n, p), beta, Switch(kind, eps)


@settings(max_examples=150, deadline=None)
@given(team=coupled_team())
def test_edge_coupling_sums_to_zero_over_the_team(team):
    n, edges, z, beta, sw = team
    terms = _edge_terms(edges, z, beta, sw)
    # (a) Exactly zero edge by edge: fl(z_j - z_i) = -fl(z_i - z_j) exactly in IEEE round-to-nearest,
    # sgn and clip(./eps) are exactly odd, and max(beta_i, beta_j) is symmetric, so the two
    # directed terms of an edge are exact negatives and their float sum is exactly 0.0.
    for i, j in edges:
        s = terms[(i, j)] + terms[(j, i)]
        assert np.all(s == 0.0), (i, j, s)
    # The same holds for the exact (correctly rounded) sum of all 2|E| terms in any order.
    allt = np.array(list(terms.values()))
    for k in range(z.shape[1]):
        assert math.fsum(allt[:, k].tolist()) == 0.0
    # (b) Summed the way the filter does it -- per agent over its neighbours, then across agents --
    # the total is NOT exactly zero in general: the per-agent partial sums are rounded, and
    # the rounding errors of different agents need not cancel (see the concrete example in the
    # next test). Recursive summation of m terms with exact sum 0 errs by at most
    # (m - 1) * u * sum|t| (u = 2^-53); we allow 2 m eps_machine * sum|t|.
    per_agent = np.zeros_like(z)
    for i in range(n):
        for j in sorted({b for a_, b in terms if a_ == i}):
            per_agent[i] += terms[(i, j)]
    total = per_agent.sum(axis=0)
    m = len(terms)
    scale = np.abs(allt).sum(axis=0)
    assert np.all(np.abs(total) <= 2 * m * np.finfo(float).eps * scale), (total, scale)


def test_per_agent_summation_of_edge_terms_leaves_a_rounding_residue():
    # Path 0 - 1 - 2, z = [0, 1, 0], beta = [0.1, 0.05, 0.2] so beta_01 = 0.1, beta_12 = 0.2; sgn.
    # Terms: t01 = 0.1 sgn(-1) = -0.1, t10 = +0.1, t12 = 0.2 sgn(1) = 0.2, t21 = -0.2.
    # Per agent: S0 = -0.1, S1 = 0.1 + 0.2 = 0.30000000000000004, S2 = -0.2;
    # S0 + S1 + S2 = 2.7755575615628914e-17 (one ulp of 0.2), not 0, although each edge cancels exactly.
    edges = [(0, 1), (1, 2)]
    z = np.array([[0.0], [1.0], [0.0]])
    beta = a(0.1, 0.05, 0.2)
    terms = _edge_terms(edges, z, beta, SGN)
    for i, j in edges:
        assert terms[(i, j)][0] + terms[(j, i)][0] == 0.0
    s = [terms[(0, 1)][0], terms[(1, 0)][0] + terms[(1, 2)][0], terms[(2, 1)][0]]
    assert s[0] + s[1] + s[2] != 0.0
    assert abs(s[0] + s[1] + s[2]) <= 2 * np.finfo(float).eps * 0.6


def test_node_coupling_does_not_sum_to_zero_for_unequal_beta():
    # ALGORITHMS.md finding 2. Two agents joined by one edge, z = [1, 0], beta = [1, 2], sgn:
    # dz_sum_0 = z0 - z1 = 1, dz_sum_1 = -1; node terms [1 * 1, 2 * (-1)] = [1, -2]; sum = -1 != 0.
    z = np.array([[1.0], [0.0]])
    beta = np.array([[1.0], [2.0]])
    dz_sum = np.array([z[0] - z[1], z[1] - z[0]])
    node = node_coupling(dz_sum, beta, SGN)
    np.testing.assert_allclose(node, np.array([[1.0], [-2.0]]), **TOL)
    assert node.sum() == -1.0
    # The edge-wise form on the same state: beta_01 = 2, terms [2, -2], sum exactly 0.
    edge = np.array(
        [
            edge_coupling_terms(z[0] - z[1], edge_gain(beta[0], beta[1]), SGN),
            edge_coupling_terms(z[1] - z[0], edge_gain(beta[1], beta[0]), SGN),
        ]
    )
    np.testing.assert_allclose(edge, np.array([[2.0], [-2.0]]), **TOL)
    assert edge.sum() == 0.0


def test_node_coupling_with_equal_beta_sums_to_zero_on_a_ring():
    # With one common beta the node-wise sum vanishes on this state: ring 0-1-2-3, z = [0, 1, 2, 3]
    # dz_sum = [2z0 - z1 - z3, ...] = [-4, 0, 0, 4]: sgn = [-1, 0, 0, 1], times 5 sums to 0.
    z = a(0.0, 1.0, 2.0, 3.0)[:, None]
    nb = {0: (1, 3), 1: (0, 2), 2: (1, 3), 3: (2, 0)}
    dz_sum = np.array([sum(z[i] - z[j] for j in nb[i]) for i in range(4)])
    np.testing.assert_allclose(dz_sum[:, 0], a(-4.0, 0.0, 0.0, 4.0), **TOL)
    assert node_coupling(dz_sum, 5.0, SGN).sum() == 0.0


# --------------------------------------------------------------------------- gain checks
def test_theorem1_violations():
    # The paper's beta = 25 against r_bar + vr_bar = 26 + 2.719 = 28.719: one violation.
    out = theorem1_violations(25.0, 26.0, 2.719, 15.0)
    assert len(out) == 1 and "Theorem 1" in out[0] and "beta" in out[0]
    assert theorem1_violations(30.0, 26.0, 2.719, 15.0) == []
    # equality is not enough (strict inequality)
    assert len(theorem1_violations(28.0, 26.0, 2.0, 15.0)) == 1
    out = theorem1_violations(30.0, 26.0, 2.0, 0.0)
    assert len(out) == 1 and "alpha" in out[0]
    assert all("\n" not in s for s in theorem1_violations(1.0, 26.0, 2.0, -1.0))


def test_theorem2_violations():
    assert theorem2_violations(3.0, 2.0, 1.0, 15.0, 2.0) == []
    out = theorem2_violations(2.0, 2.0, 1.0, 15.0, 2.0)  # eta = kappa
    assert len(out) == 1 and "eta" in out[0] and "kappa" in out[0]
    out = theorem2_violations(3.0, 1.0, 1.0, 15.0, 2.0)  # kappa = 1
    assert len(out) == 1 and "kappa > 1" in out[0]
    for k, name in enumerate(("gamma", "alpha", "mu")):
        vals = [1.0, 15.0, 2.0]
        vals[k] = 0.0
        out = theorem2_violations(3.0, 2.0, *vals)
        assert len(out) == 1 and name in out[0]


def test_auto_eps_is_the_gain_times_the_layer_time_and_ignores_the_step():
    # eps = k x 0.625 ms, whatever the integration step (the former rule's value at dt = 1e-3):
    # 100 x 0.625e-3 = 0.0625. A digital controller holding its input 4 ms keeps its layer stable at
    # its own rate: 100 x 4e-3 / 1.6 = 0.25.
    np.testing.assert_allclose(auto_eps(100.0), 0.0625, rtol=1e-15, atol=0)
    np.testing.assert_allclose(auto_eps(100.0, 5e-4), 0.0625, rtol=1e-15, atol=0)
    np.testing.assert_allclose(auto_eps(100.0, 4e-3), 0.25, rtol=1e-15, atol=0)
    assert isinstance(auto_eps(100.0), float)


@pytest.mark.parametrize("sw", [Switch("sgn"), Switch("sat", 0.5), Switch("sat", 3e-3)])
def test_scalar_switch_equals_the_array_switch(sw: Switch) -> None:
    rng = np.random.default_rng(0)
    z = np.r_[rng.normal(size=200) * 10.0 ** rng.integers(-4, 3, size=200), 0.0, -0.0, 1e-300, np.nan, np.inf, -np.inf]
    f = sw.scalar()
    got = np.array([f(float(v)) for v in z])
    np.testing.assert_array_equal(got, sw(z))
