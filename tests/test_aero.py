"""The CA(Mach) interpolants: table values, smoothness, monotonicity, scipy's PCHIP as the reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import PchipInterpolator

from stagejax.physics import AxialAerodynamics
from stagejax.physics.aero import monotone_cubic
from stagejax.scenarios.vehicle_data import load_vehicle_data

AERO = load_vehicle_data().vehicle.aero
MACH = np.asarray(AERO.mach)
CA = np.asarray(AERO.ca)


def test_vlm1_data_selects_the_monotone_cubic():
    assert AERO.interpolation == "monotone-cubic"


@pytest.mark.parametrize("kind", ["monotone-cubic", "linear"])
def test_passes_through_the_table_and_holds_the_ends(kind):
    aero = AxialAerodynamics(MACH, CA, 1.67, interpolation=kind)
    np.testing.assert_allclose(aero.coefficient(jnp.asarray(MACH)), CA, rtol=0, atol=1e-15)
    np.testing.assert_allclose(aero.coefficient(jnp.asarray([-1.0, 7.0])), [CA[0], CA[-1]], atol=1e-15)


def test_interior_intervals_match_scipy_pchip():
    # scipy uses the same Fritsch-Carlson interior slopes; its end slopes come from a one-sided formula,
    # ours are zero (C1 constant extrapolation), so only intervals away from the two ends are compared.
    x = np.linspace(MACH[1], MACH[-2], 2001)
    ours = np.asarray(monotone_cubic(jnp.asarray(x), jnp.asarray(MACH), jnp.asarray(CA)))
    np.testing.assert_allclose(ours, PchipInterpolator(MACH, CA)(x), rtol=0, atol=1e-14)


def test_monotone_between_nodes():
    # No overshoot: on each interval the curve stays between its two table values.
    for a, b, fa, fb in zip(MACH[:-1], MACH[1:], CA[:-1], CA[1:], strict=True):
        y = np.asarray(AERO.coefficient(jnp.linspace(a, b, 201)))
        assert y.min() >= min(fa, fb) - 1e-15 and y.max() <= max(fa, fb) + 1e-15


def test_derivative_is_continuous_at_the_nodes_and_ends():
    dca = jax.vmap(jax.grad(AERO.coefficient))
    h = 1e-9
    nodes = jnp.asarray(MACH)
    left, right = dca(nodes - h), dca(nodes + h)
    # The one-sided slopes agree to O(h * CA''); at the linear table's nodes they differ by up to 1.45.
    np.testing.assert_allclose(left, right, rtol=0, atol=1e-6)
    linear = AxialAerodynamics(MACH, CA, 1.67, interpolation="linear")
    jumps = jax.vmap(jax.grad(linear.coefficient))(nodes[1:-1] + h) - jax.vmap(jax.grad(linear.coefficient))(
        nodes[1:-1] - h
    )
    assert float(jnp.max(jnp.abs(jumps))) > 1.0


def test_gradient_matches_central_differences():
    x = jnp.linspace(0.05, 5.5, 97)
    g = jax.vmap(jax.grad(AERO.coefficient))(x)
    h = 1e-6
    fd = (AERO.coefficient(x + h) - AERO.coefficient(x - h)) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=0, atol=1e-7)


def test_unknown_interpolation_is_refused():
    with pytest.raises(ValueError, match="interpolation='spline'"):
        AxialAerodynamics(MACH, CA, 1.67, interpolation="spline")
