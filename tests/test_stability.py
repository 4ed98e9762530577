"""The stability kernel: spectral radius, the stability triangle, projection, the reflection parameterisation,
and the stability-constrained WLS, each against an independent computation."""

import numpy as np
import pytest

from online_lmn.regressors import PRESETS, RegressorSpec, parse_term
from online_lmn.stability import (ARPart, ar_to_reflection, is_stable, project_stable, reflection_to_ar,
                                  spectral_radius, stable_wls)
from online_lmn.wls import weighted_least_squares


def _roots_radius(a):
    return np.array([np.abs(np.roots(np.r_[1.0, -row])).max() if row.size else 0.0 for row in a])


@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_spectral_radius_equals_polynomial_roots(rng, order):
    a = rng.normal(size=(500, order)) * 1.3
    np.testing.assert_allclose(spectral_radius(a), _roots_radius(a), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_stability_test_agrees_with_the_radius(rng, order):
    a = rng.normal(size=(20000, order))
    rho = rng.uniform(0.3, 1.0, 20000)
    assert np.array_equal(is_stable(a, rho), _roots_radius(a) <= rho + 1e-12)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_projection_is_the_identity_on_stable_and_lands_inside(rng, order):
    a = rng.normal(size=(400, order)) * 1.2
    p, changed = project_stable(a, 0.98)
    assert np.array_equal(changed, _roots_radius(a) > 0.98 + 1e-12)
    assert np.array_equal(p[~changed], a[~changed])
    assert np.all(_roots_radius(p) <= 0.98)
    # poles inside stay where they were; those outside move radially onto the rim (angle kept)
    for i in np.flatnonzero(changed)[:20]:
        before, after = np.roots(np.r_[1, -a[i]]), np.roots(np.r_[1, -p[i]])
        moved = np.where(np.abs(before) > 0.98, before * 0.98 / np.abs(before), before)
        for z in moved:
            assert np.min(np.abs(after - z)) < 1e-4


@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_reflection_coefficients_cover_exactly_the_stable_set(rng, order):
    for _ in range(50):
        k = rng.uniform(-0.999, 0.999, order)
        a, jac = reflection_to_ar(k, 0.95)
        assert _roots_radius(a[None])[0] < 0.95
        np.testing.assert_allclose(ar_to_reflection(a, 0.95), k, atol=1e-9)
        eps = 1e-7
        fd = np.column_stack([(reflection_to_ar(k + eps * e, 0.95)[0] - a) / eps for e in np.eye(order)])
        np.testing.assert_allclose(jac, fd, atol=1e-6)


def test_ar_part_of_presets_and_custom_specs():
    ay = PRESETS["extended"]["ay"]
    part = ARPart.from_spec(ay)
    assert part.columns == (ay.names.index("ay(k-1)"), ay.names.index("ay(k-2)")) and part.contiguous
    gap = RegressorSpec("ay", tuple(parse_term(t) for t in ("ay(k-1)", "ay(k-3)", "steer(k)")))
    assert ARPart.from_spec(gap).columns == (0, -1, 1) and not ARPart.from_spec(gap).contiguous
    theta = np.array([[0.5, 2.0, 0.3, 1.0]])
    scale = np.array([4.0, 2.0, 1.0])
    np.testing.assert_allclose(ARPart.from_spec(gap).coefficients(theta, scale), [[0.5, 0.0, 0.15]])  # / scale


def test_stable_wls_keeps_a_stable_solution_and_repairs_an_unstable_one(rng):
    n = 800
    y = np.zeros(n)
    u = rng.normal(size=n)
    for k in range(2, n):  # a stable truth: poles 0.9 and 0.5
        y[k] = 1.4 * y[k - 1] - 0.45 * y[k - 2] + 0.3 * u[k] + rng.normal(0, 0.01)
    spec = RegressorSpec("ay", tuple(parse_term(t) for t in ("ay(k-1)", "ay(k-2)", "steer(k)")))
    part = ARPart.from_spec(spec)
    z = np.column_stack([y[1:-1], y[:-2], u[2:]])
    scale = np.ones(3)
    r = np.column_stack([np.ones(n - 2), z])
    w = np.ones(n - 2)
    theta, info, active = stable_wls(r, y[2:], w, part, scale, 0.98)
    assert not active
    np.testing.assert_array_equal(theta, weighted_least_squares(r, y[2:], w)[0])
    theta, _, active = stable_wls(r, y[2:], w, part, scale, 0.8)  # the truth's 0.9 pole is outside 0.8
    assert active and spectral_radius(part.coefficients(theta[None], scale))[0] <= 0.8
