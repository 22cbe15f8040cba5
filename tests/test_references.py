"""References of agents/model/references.py: closed forms, derivatives, bank evaluation, shapes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.model.references import (
    Reference,
    bank_of,
    constant,
    evaluate_bank,
    ramp,
    sinusoid,
    sum_of_sinusoids,
)

PI = math.pi

# The paper's r_1(t) = [3 sin(pi t / 25), 4 cos(pi t / 50)].
PAPER_R1 = sinusoid([3.0, 4.0], [PI / 25, PI / 50], phase=[0.0, PI / 2])

REFS = {
    "constant": constant([1.5, -2.0]),
    "sinusoid": sinusoid([2.0, 0.5], [1.3, 3.0], phase=[0.4, -1.0], offset=[1.0, -1.0]),
    "sum-of-sinusoids": sum_of_sinusoids(
        [
            {"amplitude": [1.0, 2.0], "omega": [0.5, 2.0], "phase": [0.0, 0.3]},
            {"amplitude": [0.25, -1.0], "omega": [3.0, 0.7]},
        ],
        offset=[0.5, 0.0],
    ),
    "ramp": ramp([0.5, -2.0], offset=[1.0, 3.0]),
    "paper-r1": PAPER_R1,
}
T_PTS = np.array([0.0, 0.37, 1.0, 2.5, 7.0, 12.5, 40.0])


def test_paper_reference_by_hand():
    # t = 12.5: r = [3 sin(pi/2), 4 cos(pi/4)] = [3, 2 sqrt 2]
    r, vr, ar = PAPER_R1.evaluate(12.5)
    np.testing.assert_allclose(r, [3.0, 2.0 * math.sqrt(2.0)], rtol=1e-14, atol=1e-14)
    # vr = [3 (pi/25) cos(pi/2), -4 (pi/50) sin(pi/4)] = [0, -(4 pi / 50) / sqrt 2]
    np.testing.assert_allclose(vr, [0.0, -4 * PI / 50 / math.sqrt(2.0)], rtol=1e-14, atol=1e-14)
    # ar = [-3 (pi/25)^2, -4 (pi/50)^2 cos(pi/4)]
    np.testing.assert_allclose(ar, [-3 * (PI / 25) ** 2, -4 * (PI / 50) ** 2 / math.sqrt(2.0)], rtol=1e-14, atol=1e-14)
    # t = 0: r = [0, 4], vr = [3 pi / 25, 0], ar = [0, -4 (pi/50)^2]
    r, vr, ar = PAPER_R1.evaluate(0.0)
    np.testing.assert_allclose(r, [0.0, 4.0], rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(vr, [3 * PI / 25, 0.0], rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(ar, [0.0, -4 * (PI / 50) ** 2], rtol=1e-14, atol=1e-14)


def test_constant_and_ramp_by_hand():
    r, vr, ar = constant([1.5, -2.0]).evaluate([0.0, 10.0])
    np.testing.assert_array_equal(r, [[1.5, -2.0], [1.5, -2.0]])
    np.testing.assert_array_equal(vr, np.zeros((2, 2)))
    np.testing.assert_array_equal(ar, np.zeros((2, 2)))
    # ramp: r(4) = [1 + 0.5 * 4, 3 - 2 * 4] = [3, -5], vr = slope, ar = 0
    r, vr, ar = ramp([0.5, -2.0], offset=[1.0, 3.0]).evaluate(4.0)
    np.testing.assert_allclose(r, [3.0, -5.0], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(vr, [0.5, -2.0])
    np.testing.assert_array_equal(ar, [0.0, 0.0])


def test_sum_of_sinusoids_by_hand():
    # r(t) = [sin(t) + 2 sin(3 t + pi/2)]; at t = pi/2: 1 + 2 cos(3 pi/2) = 1
    # vr = cos(t) + 6 cos(3t + pi/2) = 0 - 6 sin(3 pi / 2) = 6
    # ar = -sin(t) - 18 sin(3t + pi/2) = -1 - 18 cos(3 pi/2) = -1
    terms = [{"amplitude": [1.0], "omega": [1.0]}, {"amplitude": [2.0], "omega": [3.0], "phase": [PI / 2]}]
    ref = sum_of_sinusoids(terms)
    r, vr, ar = ref.evaluate(PI / 2)
    np.testing.assert_allclose(r, [1.0], rtol=0, atol=1e-14)
    np.testing.assert_allclose(vr, [6.0], rtol=0, atol=1e-14)
    np.testing.assert_allclose(ar, [-1.0], rtol=0, atol=1e-14)


@pytest.mark.parametrize("name", list(REFS))
def test_velocity_and_acceleration_match_central_differences(name):
    ref = REFS[name]
    # h = 1e-5; truncation h^2 / 6 |r'''| <= 1e-10 / 6 * 2 * 3^3 ~ 1e-9, rounding ~ 1e-16 |r| / h ~ 1e-10 (|r| < 10
    # except the ramp at t = 40, |r| ~ 80: ~ 1e-9); so 1e-7 absolute is a safe bound.
    h = 1e-5
    r_p, vr_p, _ = ref.evaluate(T_PTS + h)
    r_m, vr_m, _ = ref.evaluate(T_PTS - h)
    _, vr, ar = ref.evaluate(T_PTS)
    np.testing.assert_allclose((r_p - r_m) / (2 * h), vr, rtol=0, atol=1e-7)
    np.testing.assert_allclose((vr_p - vr_m) / (2 * h), ar, rtol=0, atol=1e-7)


def test_boundedness():
    assert REFS["ramp"].bounded is False
    for name in ("constant", "sinusoid", "sum-of-sinusoids", "paper-r1"):
        assert REFS[name].bounded is True
    # a ramp of slope zero is a constant and bounded; one non-zero slope component suffices to be unbounded
    assert ramp([0.0, 0.0]).bounded is True
    assert ramp([0.0, 1e-9]).bounded is False


def test_kind_and_dim():
    for name in ("constant", "sinusoid", "sum-of-sinusoids", "ramp"):
        assert REFS[name].kind == name
        assert REFS[name].dim == 2
    assert REFS["sum-of-sinusoids"].n_terms == 2
    assert REFS["constant"].n_terms == 0
    assert constant(3.0).dim == 1


@pytest.mark.parametrize("t", [0.7, np.float64(0.7), np.array(0.7)])
def test_shapes_scalar_time(t):
    for ref in REFS.values():
        for z in ref.evaluate(t):
            assert z.shape == (2,)
    bank = bank_of(list(REFS.values()))
    for z in evaluate_bank(bank, t):
        assert z.shape == (len(REFS), 2)


def test_shapes_vector_time():
    for ref in REFS.values():
        for z in ref.evaluate(T_PTS):
            assert z.shape == (len(T_PTS), 2)
        for z in ref.evaluate([1.0]):
            assert z.shape == (1, 2)
    bank = bank_of(list(REFS.values()))
    for z in evaluate_bank(bank, T_PTS):
        assert z.shape == (len(T_PTS), len(REFS), 2)


def test_bank_of_a_list_equals_per_reference_evaluation():
    refs = list(REFS.values())  # mixed numbers of terms (0, 1, 2): padding must not change anything
    bank = bank_of(refs)
    got = evaluate_bank(bank, T_PTS)
    for n, ref in enumerate(refs):
        want = ref.evaluate(T_PTS)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_allclose(g[:, n], w, rtol=1e-15, atol=1e-15)
    got0 = evaluate_bank(bank, 2.5)
    for n, ref in enumerate(refs):
        for g, w in zip(got0, ref.evaluate(2.5), strict=True):
            np.testing.assert_allclose(g[n], w, rtol=1e-15, atol=1e-15)


def test_bank_of_a_list_of_lists():
    rows = [[REFS["constant"], REFS["sinusoid"]], [REFS["ramp"], REFS["sum-of-sinusoids"]], [PAPER_R1, PAPER_R1]]
    bank = bank_of(rows)
    assert bank.offset.shape == (3, 2, 2)
    got = evaluate_bank(bank, T_PTS)
    assert got[0].shape == (len(T_PTS), 3, 2, 2)
    for b, row in enumerate(rows):
        for n, ref in enumerate(row):
            for g, w in zip(got, ref.evaluate(T_PTS), strict=True):
                np.testing.assert_allclose(g[:, b, n], w, rtol=1e-15, atol=1e-15)


def test_bank_of_constants_only_has_no_terms():
    bank = bank_of([constant([1.0, 2.0]), constant([3.0, 4.0])])
    assert bank.amplitude.shape == (0, 2, 2)
    r, vr, ar = evaluate_bank(bank, 5.0)
    np.testing.assert_array_equal(r, [[1.0, 2.0], [3.0, 4.0]])
    np.testing.assert_array_equal(vr, np.zeros((2, 2)))


def test_bad_construction_is_a_value_error():
    with pytest.raises(ValueError):
        sum_of_sinusoids([])
    with pytest.raises(ValueError, match="components"):
        sinusoid([1.0, 2.0], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="components"):
        ramp([1.0, 2.0], offset=[0.0])
    with pytest.raises(ValueError, match="list of numbers"):
        constant([[1.0, 2.0]])


def test_reference_is_frozen_and_hashable():
    ref = constant([1.0, 2.0])
    assert isinstance(ref, Reference)
    assert hash(ref) == hash(constant([1.0, 2.0]))
    with pytest.raises(AttributeError):
        ref.kind = "ramp"  # type: ignore[misc]
