"""Plants of agents/model/plants.py: hand-computed values, the regressor identity, skew symmetry, stacks."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.model.plants import PointMass, TwoLinkArm, double_rhs, el_plant, single_rhs

TOL = {"rtol": 1e-13, "atol": 1e-13}


def a(*v: float) -> np.ndarray:
    return np.array(v, dtype=float)


def vec(n: int, lo: float = -10.0, hi: float = 10.0):
    return st.lists(st.floats(lo, hi, allow_nan=False, allow_infinity=False), min_size=n, max_size=n).map(np.array)


arm_params = st.fixed_dictionaries(
    {
        "m1": st.floats(0.1, 5.0),
        "m2": st.floats(0.1, 5.0),
        "l1": st.floats(0.1, 3.0),
        "lc1": st.floats(0.05, 2.0),
        "lc2": st.floats(0.05, 2.0),
        "I1": st.floats(0.0, 2.0),
        "I2": st.floats(0.0, 2.0),
        "g0": st.floats(0.0, 20.0),
    }
)


# --------------------------------------------------------------------------- integrators
def test_single_and_double_rhs():
    u = a(1.0, -2.0)
    np.testing.assert_array_equal(single_rhs(u), u)
    xd, vd = double_rhs(a(3.0, 4.0), u)
    np.testing.assert_array_equal(xd, a(3.0, 4.0))
    np.testing.assert_array_equal(vd, u)


# --------------------------------------------------------------------------- point mass
def test_point_mass_matrices_and_regressor_by_hand():
    pm = PointMass(m=2.0, c=0.5)
    x, v = a(1.0, 2.0), a(2.0, 4.0)
    np.testing.assert_array_equal(pm.theta, a(2.0, 0.5))
    np.testing.assert_array_equal(pm.M(x), np.array([[2.0, 0.0], [0.0, 2.0]]))
    np.testing.assert_array_equal(pm.C(x, v), np.array([[0.5, 0.0], [0.0, 0.5]]))
    np.testing.assert_array_equal(pm.g(x), a(0.0, 0.0))
    chi, psi = a(1.0, -1.0), a(3.0, 0.5)
    # Y = [chi, psi] as columns: [[1, 3], [-1, 0.5]]
    np.testing.assert_array_equal(pm.Y(x, v, chi, psi), np.array([[1.0, 3.0], [-1.0, 0.5]]))
    # Y [2, 0.5] = [2 + 1.5, -2 + 0.25] = [3.5, -1.75]
    np.testing.assert_allclose(pm.Y_theta(x, v, chi, psi, a(2.0, 0.5)), a(3.5, -1.75), **TOL)
    # Y^T s with s = [1, 2]: [1 - 2, 3 + 1] = [-1, 4]
    np.testing.assert_allclose(pm.Yt_s(x, v, chi, psi, a(1.0, 2.0)), a(-1.0, 4.0), **TOL)


def test_point_mass_acceleration_is_u_minus_cv_over_m():
    # m = 2, c = 0.5, u = [1, -2], v = [2, 4]: ((1 - 1) / 2, (-2 - 2) / 2) = (0, -2)
    pm = PointMass(m=2.0, c=0.5)
    np.testing.assert_allclose(pm.acceleration(a(9.0, 9.0), a(2.0, 4.0), a(1.0, -2.0)), a(0.0, -2.0), **TOL)


def test_point_mass_per_agent_parameters_on_a_stack():
    # agent 0 as above -> [0, -2]; agent 1: m = 4, c = 1, u = [4, 0], v = [1, -1]: [(4 - 1) / 4, (0 + 1) / 4]
    pm = PointMass(m=a(2.0, 4.0), c=a(0.5, 1.0))
    x = np.zeros((2, 2))
    v = np.array([[2.0, 4.0], [1.0, -1.0]])
    u = np.array([[1.0, -2.0], [4.0, 0.0]])
    np.testing.assert_allclose(pm.acceleration(x, v, u), np.array([[0.0, -2.0], [0.75, 0.25]]), **TOL)
    np.testing.assert_array_equal(pm.theta, np.array([[2.0, 0.5], [4.0, 1.0]]))
    assert pm.M(x).shape == (2, 2, 2) and pm.C(x, v).shape == (2, 2, 2)
    np.testing.assert_array_equal(pm.M(x)[1], 4.0 * np.eye(2))
    np.testing.assert_array_equal(pm.C(x, v)[1], 1.0 * np.eye(2))


def test_point_mass_any_dimension():
    pm = PointMass(1.5, 0.6)
    x = np.zeros(3)
    assert pm.M(x).shape == (3, 3)
    assert pm.Y(x, x, x, x).shape == (3, 2)
    # m = 1.5, c = 0.6, v = [1, 0, -1], u = [0.6, 0, 0]: [(0.6 - 0.6) / 1.5, 0, (0 + 0.6) / 1.5] = [0, 0, 0.4]
    np.testing.assert_allclose(pm.acceleration(x, a(1.0, 0.0, -1.0), a(0.6, 0.0, 0.0)), a(0.0, 0.0, 0.4), **TOL)


# --------------------------------------------------------------------------- two-link arm by hand
def test_two_link_arm_theta_M_g_by_hand():
    arm = TwoLinkArm()  # m1 = m2 = l1 = 1, lc1 = lc2 = 0.5, I1 = I2 = 0.1, g0 = 9.81
    # theta_1 = 1 * 0.25 + 1 * (1 + 0.25) + 0.1 + 0.1 = 1.7; theta_2 = 1 * 1 * 0.5 = 0.5
    # theta_3 = 0.25 + 0.1 = 0.35; theta_4 = 0.5 + 1 = 1.5; theta_5 = 0.5
    np.testing.assert_allclose(arm.theta, a(1.7, 0.5, 0.35, 1.5, 0.5), **TOL)
    # x = 0: M = [[1.7 + 2 * 0.5, 0.35 + 0.5], [0.85, 0.35]] = [[2.7, 0.85], [0.85, 0.35]]
    np.testing.assert_allclose(arm.M(a(0.0, 0.0)), np.array([[2.7, 0.85], [0.85, 0.35]]), **TOL)
    # g(0) = [1.5 * 9.81 + 0.5 * 9.81, 0.5 * 9.81] = [19.62, 4.905]
    np.testing.assert_allclose(arm.g(a(0.0, 0.0)), a(19.62, 4.905), **TOL)
    # x = [pi/2, 0]: both links vertical, cos = 0, no gravity torque
    np.testing.assert_allclose(arm.g(a(np.pi / 2, 0.0)), a(0.0, 0.0), rtol=0, atol=1e-14)
    # C at x2 = pi/2 (h = theta_2 sin(pi/2) = 0.5), v = [1, 2]:
    # [[-h q2d, -h (q1d + q2d)], [h q1d, 0]] = [[-1, -1.5], [0.5, 0]]
    np.testing.assert_allclose(arm.C(a(0.0, np.pi / 2), a(1.0, 2.0)), np.array([[-1.0, -1.5], [0.5, 0.0]]), **TOL)


def test_two_link_arm_regressor_by_hand():
    arm = TwoLinkArm(g0=10.0)
    v, chi, psi = a(1.0, 2.0), a(1.0, 2.0), a(3.0, 4.0)
    # x = [0, 0]: cos = 1, sin = 0:
    #   row1 = [c1, 2 c1 + c2, c2, g0, g0] = [1, 4, 2, 10, 10]
    #   row2 = [0, c1, c1 + c2, 0, g0] = [0, 1, 3, 0, 10]
    np.testing.assert_allclose(
        arm.Y(a(0.0, 0.0), v, chi, psi), np.array([[1.0, 4.0, 2.0, 10.0, 10.0], [0.0, 1.0, 3.0, 0.0, 10.0]]), **TOL
    )
    # x = [0, pi/2]: c2 = 0, s2 = 1, c1 = 1, c12 = 0:
    #   row1[1] = -(q2d b1 + (q1d + q2d) b2) = -(2 * 3 + 3 * 4) = -18; row2[1] = q1d b1 = 3
    np.testing.assert_allclose(
        arm.Y(a(0.0, np.pi / 2), v, chi, psi),
        np.array([[1.0, -18.0, 2.0, 10.0, 0.0], [0.0, 3.0, 3.0, 0.0, 0.0]]),
        rtol=0,
        atol=1e-13,
    )


def test_two_link_arm_holds_still_under_gravity_compensation():
    arm = TwoLinkArm()
    x = a(0.3, -0.7)
    np.testing.assert_allclose(arm.acceleration(x, a(0.0, 0.0), arm.g(x)), a(0.0, 0.0), rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- properties (hypothesis)
@settings(max_examples=200, deadline=None)
@given(params=arm_params, x=vec(2, -7.0, 7.0), v=vec(2), chi=vec(2), psi=vec(2))
def test_two_link_arm_regressor_identity(params, x, v, chi, psi):
    arm = TwoLinkArm(**params)
    lhs = arm.Y(x, v, chi, psi) @ arm.theta
    rhs = arm.M(x) @ chi + arm.C(x, v) @ psi + arm.g(x)
    # entries are sums of a few products of O(100) magnitudes: 1e-12 relative, 1e-10 absolute
    np.testing.assert_allclose(lhs, rhs, rtol=1e-12, atol=1e-10)


@settings(max_examples=200, deadline=None)
@given(m=st.floats(0.1, 10.0), c=st.floats(0.0, 5.0), x=vec(2), v=vec(2), chi=vec(2), psi=vec(2))
def test_point_mass_regressor_identity(m, c, x, v, chi, psi):
    pm = PointMass(m, c)
    lhs = pm.Y(x, v, chi, psi) @ pm.theta
    rhs = pm.M(x) @ chi + pm.C(x, v) @ psi + pm.g(x)
    np.testing.assert_allclose(lhs, rhs, rtol=1e-13, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(params=arm_params, x=vec(2, -7.0, 7.0), v=vec(2))
def test_two_link_arm_mdot_minus_2c_is_skew(params, x, v):
    arm = TwoLinkArm(**params)
    th = arm.theta
    # Analytic Mdot along v: only cos(x2) varies, d/dt cos(x2) = -sin(x2) q2d:
    #   Mdot = [[-2 th2 s2 q2d, -th2 s2 q2d], [-th2 s2 q2d, 0]]
    s2 = np.sin(x[1])
    md = np.array([[-2 * th[1] * s2 * v[1], -th[1] * s2 * v[1]], [-th[1] * s2 * v[1], 0.0]])
    n = md - 2 * arm.C(x, v)
    np.testing.assert_allclose(n + n.T, np.zeros((2, 2)), rtol=0, atol=1e-11)
    # Mdot by central finite difference of M along the motion, h = 1e-6: truncation ~ h^2 |M'''| ~ 1e-10,
    # rounding ~ 1e-16 |M| / h ~ 1e-9 (|M| <= ~ 100); so compare to 1e-6 absolute.
    h = 1e-6
    md_fd = (arm.M(x + h * v) - arm.M(x - h * v)) / (2 * h)
    np.testing.assert_allclose(md_fd, md, rtol=0, atol=1e-6)
    n_fd = md_fd - 2 * arm.C(x, v)
    np.testing.assert_allclose(n_fd + n_fd.T, np.zeros((2, 2)), rtol=0, atol=2e-6)
    w = np.array([1.0, -0.5])
    np.testing.assert_allclose(w @ n_fd @ w, 0.0, rtol=0, atol=2e-6)


@settings(max_examples=100, deadline=None)
@given(
    params=arm_params,
    m=st.floats(0.1, 10.0),
    c=st.floats(0.0, 5.0),
    x=vec(2, -7.0, 7.0),
    v=vec(2),
    chi=vec(2),
    psi=vec(2),
    theta=vec(5),
    s=vec(2),
)
def test_y_theta_and_yt_s_equal_einsum_with_y(params, m, c, x, v, chi, psi, theta, s):
    for plant, th in ((TwoLinkArm(**params), theta), (PointMass(m, c), theta[:2])):
        Y = plant.Y(x, v, chi, psi)
        np.testing.assert_allclose(
            plant.Y_theta(x, v, chi, psi, th), np.einsum("ij,j->i", Y, th), rtol=1e-13, atol=1e-11
        )
        np.testing.assert_allclose(plant.Yt_s(x, v, chi, psi, s), np.einsum("ij,i->j", Y, s), rtol=1e-13, atol=1e-11)


@settings(max_examples=100, deadline=None)
@given(params=arm_params, x=vec(2, -7.0, 7.0), v=vec(2), u=vec(2, -100.0, 100.0))
def test_two_link_arm_acceleration_solves_the_dynamics(params, x, v, u):
    arm = TwoLinkArm(**params)
    acc = arm.acceleration(x, v, u)
    # M is positive definite; residual of M acc + C v + g - u is a few ulps of the largest term
    np.testing.assert_allclose(arm.M(x) @ acc + arm.C(x, v) @ v + arm.g(x), u, rtol=1e-9, atol=1e-8)


# --------------------------------------------------------------------------- stacks
def _check_stack(stacked, singles, x, v, chi, psi, th, s, u):
    B = x.shape[0]
    out = {
        "theta": stacked.theta,
        "M": stacked.M(x),
        "C": stacked.C(x, v),
        "g": stacked.g(x),
        "Y": stacked.Y(x, v, chi, psi),
        "Y_theta": stacked.Y_theta(x, v, chi, psi, th),
        "Yt_s": stacked.Yt_s(x, v, chi, psi, s),
        "acc": stacked.acceleration(x, v, u),
    }
    p, n = x.shape[-1], th.shape[-1]
    shapes = {
        "theta": (B, n),
        "M": (B, p, p),
        "C": (B, p, p),
        "g": (B, p),
        "Y": (B, p, n),
        "Y_theta": (B, p),
        "Yt_s": (B, n),
        "acc": (B, p),
    }
    for k, shp in shapes.items():
        assert out[k].shape == shp, k
    for b, one in enumerate(singles):
        ref = {
            "theta": one.theta,
            "M": one.M(x[b]),
            "C": one.C(x[b], v[b]),
            "g": one.g(x[b]),
            "Y": one.Y(x[b], v[b], chi[b], psi[b]),
            "Y_theta": one.Y_theta(x[b], v[b], chi[b], psi[b], th[b]),
            "Yt_s": one.Yt_s(x[b], v[b], chi[b], psi[b], s[b]),
            "acc": one.acceleration(x[b], v[b], u[b]),
        }
        for k in shapes:
            np.testing.assert_allclose(out[k][b], ref[k], rtol=1e-13, atol=1e-12, err_msg=k)


@pytest.mark.parametrize("model", ["point-mass", "two-link-arm"])
def test_stack_with_per_agent_parameters_equals_one_agent_results(model):
    rng = np.random.default_rng(3)
    B = 4
    x, v, chi, psi, s, u = (rng.normal(size=(B, 2)) for _ in range(6))
    if model == "point-mass":
        m, c = rng.uniform(0.5, 2, B), rng.uniform(0, 1, B)
        stacked = PointMass(m=m, c=c)
        singles = [PointMass(float(m[b]), float(c[b])) for b in range(B)]
        th = rng.normal(size=(B, 2))
    else:
        keys = ("m1", "m2", "l1", "lc1", "lc2", "I1", "I2")
        vals = {k: rng.uniform(0.2, 2.0, B) for k in keys}
        stacked = TwoLinkArm(**vals, g0=9.81)
        singles = [TwoLinkArm(**{k: float(vals[k][b]) for k in keys}, g0=9.81) for b in range(B)]
        th = rng.normal(size=(B, 5))
    _check_stack(stacked, singles, x, v, chi, psi, th, s, u)


def test_stack_with_shared_scalar_parameters():
    rng = np.random.default_rng(4)
    x, v, chi, psi, s, u = (rng.normal(size=(3, 2)) for _ in range(6))
    arm = TwoLinkArm()
    th = np.broadcast_to(arm.theta, (3, 5))
    assert arm.M(x).shape == (3, 2, 2)
    for b in range(3):
        np.testing.assert_allclose(arm.M(x)[b], arm.M(x[b]), **TOL)
        np.testing.assert_allclose(arm.acceleration(x, v, u)[b], arm.acceleration(x[b], v[b], u[b]), **TOL)
        np.testing.assert_allclose(
            arm.Y_theta(x, v, chi, psi, th)[b], arm.Y_theta(x[b], v[b], chi[b], psi[b], th[b]), **TOL
        )


def test_el_plant_factory():
    assert el_plant("point-mass", {"m": 1.0, "c": 0.5}) == PointMass(1.0, 0.5)
    assert isinstance(el_plant("two-link-arm", {"m1": 2.0}), TwoLinkArm)
    with pytest.raises(ValueError, match="point-mass"):
        el_plant("wheel", {})


@settings(max_examples=200, deadline=None)
@given(
    m=st.floats(0.1, 10.0),
    c=st.floats(0.0, 5.0),
    p=st.integers(1, 3),
    data=st.data(),
)
def test_point_mass_float_methods_equal_the_array_methods_bit_for_bit(m, c, p, data):
    # An agent process steps its point mass on floats; the engine on arrays. A lockstep run
    # equals the engine to the bit only if both give the same floats.
    chi, psi, s, v, u = (data.draw(vec(p, -50.0, 50.0)) for _ in range(5))
    theta = data.draw(vec(2, -10.0, 10.0))
    pm = PointMass(m, c)
    x = np.zeros(p)
    assert pm.Y_theta_floats(list(chi), list(psi), list(theta)) == pm.Y_theta(x, v, chi, psi, theta).tolist()
    assert pm.Yt_s_floats(list(chi), list(psi), list(s)) == pm.Yt_s(x, v, chi, psi, s).tolist()
    assert pm.acceleration_floats(list(v), list(u)) == pm.acceleration(x, v, u).tolist()
