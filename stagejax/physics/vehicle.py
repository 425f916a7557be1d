"""Multistage vehicle: propulsion of each stage and the staging mass model (paper Eqs. 14-18)."""

from __future__ import annotations

from collections.abc import Mapping

import equinox as eqx
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from .aero import AxialAerodynamics


def _as_float_array(x: ArrayLike) -> Array:
    return jnp.asarray(x, dtype=float)


class Vehicle(eqx.Module):
    """Stages in series plus a payload; every number is an array leaf so that sweeps never recompile.

    Stage k carries propellant mp_k = k_k mp_ref_k (paper Eq. 15) and structure ms_k = ms0_k + r_k mp_k
    (paper Eq. 16); the payload is m_c = kc mc_ref (paper Eq. 17). A stage whose structure does not scale
    (VLM-1 stage 3) has r_k = 0 and ms0_k equal to its structural mass. Stage indices are 1-based in the
    parameter names (k1, k2, ...) and 0-based in the arrays.

    Arguments:
        thrust_vac: (S,) vacuum thrust of each stage [N].
        isp: (S,) vacuum specific impulse [s].
        mp_ref: (S,) reference propellant mass [kg].
        ms0: (S,) structural mass independent of the propellant mass [kg].
        r: (S,) structural mass per unit propellant mass [-].
        mc_ref: payload reference mass [kg].
        aero: axial aerodynamics of the atmospheric flight.
    """

    thrust_vac: Array = eqx.field(converter=_as_float_array)
    isp: Array = eqx.field(converter=_as_float_array)
    mp_ref: Array = eqx.field(converter=_as_float_array)
    ms0: Array = eqx.field(converter=_as_float_array)
    r: Array = eqx.field(converter=_as_float_array)
    mc_ref: Array = eqx.field(converter=_as_float_array)
    aero: AxialAerodynamics

    @property
    def n_stages(self) -> int:
        """Number of stages S (static: it is a shape)."""
        return self.thrust_vac.shape[-1]

    def sizing_from(self, p: Mapping[str, ArrayLike] | None) -> Array:
        """Sizing factors (k_1, ..., k_S) from a parameter dict: p["k1"], p["k2"], ... where present, else 1.

        Arguments:
            p: static parameters of the problem (may hold other keys, e.g. kc); None means all stages at 1.

        Returns:
            (S,) sizing factors.
        """
        p = {} if p is None else p
        return jnp.stack([jnp.asarray(p.get(f"k{k + 1}", 1.0), dtype=float) for k in range(self.n_stages)])

    def propellant_mass(self, sizing: ArrayLike) -> Array:
        """Loaded propellant of each stage, mp_k = k_k mp_ref_k (paper Eq. 15).

        Arguments:
            sizing: (S,) sizing factors.

        Returns:
            (S,) propellant masses [kg].
        """
        return jnp.asarray(sizing) * self.mp_ref

    def structural_mass(self, sizing: ArrayLike) -> Array:
        """Structural mass of each stage, ms_k = ms0_k + r_k mp_k (paper Eq. 16).

        Arguments:
            sizing: (S,) sizing factors.

        Returns:
            (S,) structural masses [kg].
        """
        return self.ms0 + self.r * self.propellant_mass(sizing)

    def payload_mass(self, kc: ArrayLike) -> Array:
        """Payload mass m_c = kc mc_ref (paper Eq. 17).

        Arguments:
            kc: payload factor [-].

        Returns:
            scalar payload mass [kg].
        """
        return jnp.asarray(kc) * self.mc_ref

    def mass(self, dmp: ArrayLike, sizing: ArrayLike, kc: ArrayLike, attached: ArrayLike) -> Array:
        """Instantaneous vehicle mass: attached stages' structure and remaining propellant plus the payload.

        With all stages attached and dmp = 0 this is the lift-off mass of paper Eq. 18.

        Arguments:
            dmp: (S,) burnt propellant of each stage [kg].
            sizing: (S,) sizing factors.
            kc: payload factor [-].
            attached: (S,) 1 for a stage not yet jettisoned, 0 otherwise (float, so phases share a pytree).

        Returns:
            scalar mass [kg].
        """
        stage_mass = self.structural_mass(sizing) + self.propellant_mass(sizing) - jnp.asarray(dmp)
        return jnp.sum(jnp.asarray(attached) * stage_mass) + self.payload_mass(kc)

    def liftoff_mass(self, sizing: ArrayLike, kc: ArrayLike) -> Array:
        """Lift-off mass, paper Eq. 18.

        Arguments:
            sizing: (S,) sizing factors.
            kc: payload factor [-].

        Returns:
            scalar mass [kg].
        """
        return self.mass(jnp.zeros_like(self.mp_ref), sizing, kc, jnp.ones_like(self.mp_ref))

    def mass_flow(self, g0: ArrayLike, burning: ArrayLike) -> Array:
        """Propellant consumption rate of each stage, dmp_k/dt = burning_k T_k / (g0 Isp_k) (paper Eq. 14).

        Arguments:
            g0: standard gravity [m/s^2].
            burning: (S,) 1 for the stage that burns, 0 otherwise.

        Returns:
            (S,) mass flow [kg/s].
        """
        return jnp.asarray(burning) * self.thrust_vac / (g0 * self.isp)

    def burn_time(self, g0: ArrayLike, sizing: ArrayLike) -> Array:
        """Time to burn each stage's full load at constant vacuum thrust, mp_k g0 Isp_k / T_k.

        Arguments:
            g0: standard gravity [m/s^2].
            sizing: (S,) sizing factors.

        Returns:
            (S,) burn times [s].
        """
        return self.propellant_mass(sizing) * g0 * self.isp / self.thrust_vac
