"""Tests of the VLM-1 data file, its loader and the mass model (paper Eqs. 14-18) against docs/model.md."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stagejax.scenarios.vehicle_data import DEFAULT_PATH, load_vehicle_data

DATA = load_vehicle_data()
TEXT = DEFAULT_PATH.read_text()
G0 = 9.80665


def test_every_vlm1_value_is_loaded():
    # Exact decimal values typed from docs/model.md; the loader must not alter them (angles only
    # go through one degree-to-radian conversion, hence the 1e-15 relative tolerance there).
    earth = DATA.earth
    assert (float(earth.mu), float(earth.radius), float(earth.j2)) == (3.986004418e14, 6378137.0, 1.08263e-3)
    assert (float(earth.omega), float(earth.g0)) == (7.2921159e-5, G0)
    site = DATA.launch_site
    assert float(site.altitude) == 0.0
    np.testing.assert_allclose([site.longitude, site.latitude], np.radians([-44.3, -2.3]), rtol=1e-15)
    assert float(DATA.target.altitude) == 300e3
    np.testing.assert_allclose(DATA.target.inclination, np.radians(3.0), rtol=1e-15)

    v = DATA.vehicle
    np.testing.assert_array_equal(v.thrust_vac, [388000.0, 388000.0, 33240.0])
    np.testing.assert_array_equal(v.isp, [276.0, 276.0, 282.0])
    np.testing.assert_array_equal(v.mp_ref, [12040.0, 12040.0, 800.0])
    np.testing.assert_array_equal(v.ms0[:2], [0.0, 383.0])
    np.testing.assert_array_equal(v.r, [0.141, 0.136, 0.0])
    assert float(v.mc_ref) == 100.0
    assert float(v.aero.sref) == 1.67
    mach = [0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.2, 1.4, 1.6, 1.8, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0]
    ca = [
        0.28,
        0.28,
        0.28,
        0.29,
        0.35,
        0.64,
        0.67,
        0.69,
        0.66,
        0.62,
        0.58,
        0.55,
        0.48,
        0.42,
        0.38,
        0.355,
        0.33,
    ]
    np.testing.assert_array_equal(v.aero.mach, mach)
    np.testing.assert_array_equal(v.aero.ca, ca)
    assert DATA.stage_burn_times == (None, None, 66.56)


def test_ms3_is_one_rewritable_line():
    # The calibration rewrites `ms3 = <value>` in place; the loader must read that line as stage 3's ms0.
    lines = [line for line in TEXT.splitlines() if re.match(r"^ms3 = ", line)]
    assert len(lines) == 1
    assert float(DATA.vehicle.ms0[2]) == float(lines[0].split("=")[1])


def test_derived_numbers_of_the_model():
    # docs/model.md quotes these derived values to the digits checked: V_l0 ~ 464.7 m/s, V_f = 7725.8 m/s,
    # burn times 84 s (nominal) and 66.56 s.
    x0 = DATA.launch_site.initial_state(DATA.earth, 3)
    assert float(x0[4]) == pytest.approx(464.7, abs=0.05)
    np.testing.assert_array_equal(np.asarray(x0)[[0, 3, 5, 6, 7, 8]], [6378137.0, 0, 0, 0, 0, 0])
    assert float(DATA.target.speed(DATA.earth)) == pytest.approx(7725.8, abs=0.05)
    burn = DATA.vehicle.burn_time(DATA.earth.g0, jnp.ones(3))
    np.testing.assert_allclose(burn, [84.0, 84.0, 66.56], atol=0.02)
    # Resizing keeps thrust and Isp: burn time scales with the propellant.
    np.testing.assert_allclose(
        DATA.vehicle.burn_time(DATA.earth.g0, jnp.array([0.7, 1.2, 1.0])), burn * np.array([0.7, 1.2, 1.0])
    )


def _hand_masses(k1, k2, kc, ms3):
    """Stage masses by hand from docs/model.md (paper Eqs. 15-17)."""
    mp1, mp2, mp3 = 12040.0 * k1, 12040.0 * k2, 800.0
    ms1, ms2 = 0.0 + 0.141 * mp1, 383.0 + 0.136 * mp2
    return (ms1, mp1), (ms2, mp2), (ms3, mp3), 100.0 * kc


@pytest.mark.parametrize("k1, k2, kc", [(1.0, 1.0, 1.29), (1.0, 0.7, 1.47), (1.3, 0.7, 2.01)])
def test_mass_model_and_mass_per_phase(k1, k2, kc):
    # Sums of a few terms of order 1e4 kg: float64 roundoff ~1e-12 kg; compared at 1e-9 kg.
    ms3 = float(DATA.vehicle.ms0[2])  # read from the data so that the test survives recalibration
    (ms1, mp1), (ms2, mp2), (_, mp3), mc = _hand_masses(k1, k2, kc, ms3)
    v = DATA.vehicle
    p = {"k1": k1, "k2": k2, "kc": kc}
    sizing = v.sizing_from(p)
    np.testing.assert_array_equal(sizing, [k1, k2, 1.0])
    np.testing.assert_allclose(v.propellant_mass(sizing), [mp1, mp2, mp3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(v.structural_mass(sizing), [ms1, ms2, ms3], rtol=0, atol=1e-9)
    # Paper Eq. 18, written out.
    m0 = (
        (0.0 + (k1 * (0.141 + 1) * 12040.0)) + (383.0 + k2 * (0.136 + 1) * 12040.0) + ms3 + 800.0 + kc * 100.0
    )
    assert float(v.liftoff_mass(sizing, kc)) == pytest.approx(m0, abs=1e-9)

    # Mass at the start and end of each phase for a flight that burns each stage to depletion.
    dmp_start = {1: [0, 0, 0], 4: [0, 0, 0], 5: [mp1, 0, 0], 6: [mp1, mp2, 0], 7: [mp1, mp2, 0]}
    dmp_end = {4: [mp1, 0, 0], 5: [mp1, mp2, 0], 7: [mp1, mp2, mp3]}
    expected_start = {1: m0, 4: m0, 5: ms2 + mp2 + ms3 + mp3 + mc, 6: ms3 + mp3 + mc, 7: ms3 + mp3 + mc}
    # Stages are jettisoned at the end of their phase: the burnt-out structure is still on board there.
    expected_end = {4: m0 - mp1, 5: ms2 + ms3 + mp3 + mc, 7: ms3 + mc}
    for number, phase in enumerate(DATA.phases, start=1):
        attached = phase.attached_mask(3)
        for table, expected in [(dmp_start, expected_start), (dmp_end, expected_end)]:
            if number in table:
                got = v.mass(jnp.array(table[number], dtype=float), sizing, kc, attached)
                assert float(got) == pytest.approx(expected[number], abs=1e-9), phase.name
    # Eq. 14: the mass falls at T / (g0 Isp) while a stage burns.
    dyn = DATA.dynamics("stage-2 burn")
    x = DATA.launch_site.initial_state(DATA.earth, 3).at[6].set(mp1)
    rate = dyn(0.0, x, jnp.array([0.5, 0.0]), p)[6:]
    np.testing.assert_allclose(rate, [0.0, 388000.0 / (G0 * 276.0), 0.0], rtol=1e-15)


def test_phase_table():
    names = [phase.name for phase in DATA.phases]
    assert names == [
        "vertical climb",
        "pitch-over, first part",
        "pitch-over, second part",
        "stage-1 burn",
        "stage-2 burn",
        "coast",
        "stage-3 burn",
    ]
    assert [phase.burning for phase in DATA.phases] == [1, 1, 1, 1, 2, 0, 3]
    assert [phase.attached for phase in DATA.phases] == [(1, 2, 3)] * 4 + [(2, 3), (3,), (3,)]
    assert [phase.aero for phase in DATA.phases] == [True] * 5 + [False] * 2
    assert [phase.pitch_law for phase in DATA.phases] == ["constant"] + ["linear"] * 2 + [
        "gravity_turn"
    ] * 2 + ["linear"] * 2
    assert [phase.yaw_law for phase in DATA.phases] == ["constant"] * 5 + ["linear"] * 2
    assert [(phase.t_start, phase.t_end) for phase in DATA.phases[:4]] == [
        (0, 8),
        (8, 15),
        (15, 25),
        (25, None),
    ]
    assert DATA.phases[0].pitch_start == pytest.approx(np.pi / 2, rel=1e-15)
    assert (DATA.phases[1].pitch_end, DATA.phases[2].pitch_end) == ("theta_2", "theta_3")
    assert DATA.phases[5].pitch_start == "continuity"
    assert DATA.phases[6].duration == 66.56
    np.testing.assert_array_equal(DATA.phases[5].burning_mask(3), [0, 0, 0])
    np.testing.assert_array_equal(DATA.phases[6].burning_mask(3), [0, 0, 1])
    with pytest.raises(ValueError, match="phase 'boost' not found"):
        DATA.phase("boost")


def test_with_values_copies_and_validates_shapes():
    swept = DATA.with_values(ms0=[10.0, 400.0, 150.0], r=[0.12, 0.13, 0.0], j2=0.0, ca=np.full(17, 0.3))
    np.testing.assert_array_equal(swept.vehicle.ms0, [10.0, 400.0, 150.0])
    assert float(swept.earth.j2) == 0.0
    assert float(DATA.earth.j2) == 1.08263e-3  # the original is untouched
    np.testing.assert_array_equal(swept.vehicle.aero.ca, np.full(17, 0.3))
    with pytest.raises(ValueError, match=r"ms0 must keep its shape \(3,\)"):
        DATA.with_values(ms0=[1.0, 2.0])
    with pytest.raises(ValueError, match="unknown name 'ms3'"):
        DATA.with_values(ms3=100.0)

    # Under vmap: a technology-level sweep of the lift-off mass, one compiled function.
    ms0_1 = jnp.linspace(0.0, 200.0, 5)
    masses = jax.vmap(
        lambda m: DATA.with_values(ms0=DATA.vehicle.ms0.at[0].set(m)).vehicle.liftoff_mass(jnp.ones(3), 1.0)
    )(ms0_1)
    np.testing.assert_allclose(masses - masses[0], ms0_1, atol=1e-9)


# ---------------------------------------------------------------------------------------------------------
# Validation: one defect per temporary file, each message naming the field and the bad value.


def _replace_in_stage(text, number, old, new):
    blocks = text.split("[[stages]]")
    assert old in blocks[number], (old, number)
    blocks[number] = blocks[number].replace(old, new, 1)
    return "[[stages]]".join(blocks)


def _replace(text, old, new):
    assert old in text, old
    return text.replace(old, new, 1)


DEFECTS = [
    ("missing mu", lambda t: _replace(t, "mu = 3.986004418e14", ""), r"constants\.mu: missing"),
    ("nan constant", lambda t: _replace(t, "j2 = 1.08263e-3", "j2 = nan"), r"constants\.j2: got nan"),
    (
        "nan in a list",
        lambda t: _replace(t, "0.355, 0.33]", "nan, 0.33]"),
        r"aerodynamics\.ca\[15\]: got nan",
    ),
    (
        "zero mp_ref",
        lambda t: _replace_in_stage(t, 2, "mp_ref = 12040.0", "mp_ref = 0.0"),
        r"stages\[2\]\.mp_ref: got 0\.0; expected a positive number",
    ),
    (
        "negative mp_ref",
        lambda t: _replace_in_stage(t, 1, "mp_ref = 12040.0", "mp_ref = -5.0"),
        r"stages\[1\]\.mp_ref: got -5\.0; expected a positive",
    ),
    (
        "zero mc_ref",
        lambda t: _replace(t, "mc_ref = 100.0", "mc_ref = 0"),
        r"payload\.mc_ref: got 0\.0; expected a positive",
    ),
    (
        "negative ms0",
        lambda t: _replace_in_stage(t, 2, "ms0 = 383.0", "ms0 = -1.0"),
        r"stages\[2\]\.ms0: got -1\.0; expected a number >= 0",
    ),
    ("negative ms3", lambda t: _replace(t, "\nms3 = ", "\nms3 = -"), r"stages\[3\]\.ms3: got -\d"),
    (
        "zero thrust",
        lambda t: _replace_in_stage(t, 3, "thrust_vac = 33240.0", "thrust_vac = 0.0"),
        r"stages\[3\]\.thrust_vac: got 0\.0; expected a positive",
    ),
    (
        "negative isp",
        lambda t: _replace_in_stage(t, 1, "isp = 276.0", "isp = -276.0"),
        r"stages\[1\]\.isp: got -276\.0; expected a positive",
    ),
    ("missing isp", lambda t: _replace_in_stage(t, 2, "isp = 276.0", ""), r"stages\[2\]\.isp: missing"),
    (
        "r = 1",
        lambda t: _replace_in_stage(t, 1, "r = 0.141", "r = 1.0"),
        r"stages\[1\]\.r: got 1\.0; expected a structural ratio in \[0, 1\)",
    ),
    ("r < 0", lambda t: _replace_in_stage(t, 2, "r = 0.136", "r = -0.1"), r"stages\[2\]\.r: got -0\.1"),
    (
        "mach not increasing",
        lambda t: _replace(t, "mach = [0.0, 0.2, 0.4", "mach = [0.0, 0.4, 0.4"),
        r"aerodynamics\.mach: not strictly increasing \(mach\[1\] = 0\.4, mach\[2\] = 0\.4\)",
    ),
    (
        "ca shorter than mach",
        lambda t: _replace(t, ", 0.355, 0.33]", ", 0.355]"),
        r"aerodynamics\.ca: has 16 entries but aerodynamics\.mach has 17",
    ),
    ("missing sref", lambda t: _replace(t, "sref = 1.67", ""), r"aerodynamics\.sref: missing"),
    (
        "unknown interpolation",
        lambda t: _replace(t, 'interpolation = "monotone-cubic"', 'interpolation = "spline"'),
        r"aerodynamics\.interpolation: got 'spline'",
    ),
    ("string thrust", lambda t: _replace(t, "thrust_vac = 388000.0", 'thrust_vac = "big"'), r"got 'big'"),
    (
        "unknown pitch law",
        lambda t: _replace(t, 'pitch_law = "gravity_turn"', 'pitch_law = "zoom"'),
        r"phases\[4\]\.pitch_law: got 'zoom'; expected one of",
    ),
    (
        "burning stage not attached",
        lambda t: _replace(t, "burning = 2\nattached = [2, 3]", "burning = 2\nattached = [3]"),
        r"phases\[5\]\.burning: stage 2 not in attached",
    ),
    (
        "linear law without end",
        lambda t: _replace(t, 'pitch_end = "theta_7"', ""),
        r"phases\[7\]\.pitch_end: missing",
    ),
]


@pytest.mark.parametrize("defect, match", [(d[1], d[2]) for d in DEFECTS], ids=[d[0] for d in DEFECTS])
def test_each_defect_is_reported(tmp_path, defect, match):
    path = tmp_path / "broken.toml"
    path.write_text(defect(TEXT))
    with pytest.raises(ValueError, match=match):
        load_vehicle_data(path)


def test_zero_ms0_is_allowed_and_path_argument_works(tmp_path):
    # ms0 may be 0 (stage 1 has ms0 = 0 in the paper); a copy of the file loads to the same numbers.
    path = tmp_path / "copy.toml"
    path.write_text(TEXT)
    data = load_vehicle_data(path)
    assert float(data.vehicle.ms0[0]) == 0.0
    np.testing.assert_array_equal(data.vehicle.thrust_vac, DATA.vehicle.thrust_vac)
    assert data.path == str(path)


def test_generic_stage_count(tmp_path):
    # The loader and mass model are generic in S: drop stage 3 and the phases that refer to it.
    text = TEXT.split("[[stages]]")
    two_stage = "[[stages]]".join(text[:3]).split("# Phases")[0]
    two_stage += '[[phases]]\nname = "boost"\nburning = 1\nattached = [1, 2]\naero = true\n'
    two_stage += 'pitch_law = "constant"\npitch_start = 90.0\nyaw_law = "constant"\nyaw_start = 0.0\n'
    path = tmp_path / "two.toml"
    path.write_text(two_stage)
    data = load_vehicle_data(path)
    assert data.vehicle.n_stages == 2
    x0 = data.launch_site.initial_state(data.earth, 2)
    rates = data.dynamics("boost")(0.0, x0, jnp.array([np.pi / 2, 0.0]), {"kc": 1.0})
    assert rates.shape == (8,)
    m0 = 1.141 * 12040 + 383 + 1.136 * 12040 + 100.0
    # Vertical thrust on the pad: V_R' = T/m0 - g + centrifugal, to roundoff.
    R, lat = float(x0[0]), float(x0[2])
    g_up = 3.986004418e14 / R**2 * (1 + 1.5 * 1.08263e-3 * (1 - 3 * np.sin(lat) ** 2))
    np.testing.assert_allclose(rates[3], 388000.0 / m0 - g_up + float(x0[4]) ** 2 / R, rtol=1e-12)
