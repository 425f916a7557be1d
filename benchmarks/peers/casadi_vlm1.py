"""VLM-1 in CasADi + IPOPT: an independent implementation of the same model, mesh and constraints.

What is shared with stagejax and what is not:

* Data: read from the same TOML through `stagejax.scenarios.vehicle_data.load_vehicle_data`, so a
  recalibrated ms3 (or any other value) propagates here.
* Physics: written again here in CasADi symbols (paper Eq. 7 rates, Eq. 9 J2 gravity, Eq. 12 axial force
  along -body axis, Eq. 14 mass flow, Eqs. 15-18 mass model, vacuum thrust). The one borrowed piece is the
  atmosphere: the density and speed of sound are CasADi *linear* interpolants of log(rho) and log(a)
  sampled from `stagejax.physics.us1976` every 50 m from -5 to 86 km and every 0.25 km from 86 to 1000 km
  (the upper grid holds every row of stagejax's own upper table, where stagejax is itself log-linear, so
  there the interpolant is exact; below 86 km the interpolation error is about 4e-6 in rho). CA(Mach)
  follows the TOML's `interpolation`: the monotone cubic (Fritsch-Carlson slopes computed here in NumPy,
  zero end slopes, one cubic per interval selected by if_else) or the linear table (a sum of ramps),
  both held constant beyond the table's ends.
* Control laws: the phase table's laws with *named* angles shared between phases (psi_A one variable for
  phases 1-5, ...), and an explicit equality wherever two adjacent laws meet at different symbols (paper
  Eq. 23): theta_3 = air flight-path angle at the start of the gravity turn; the coast pitch starts at
  the gravity-turn angle at stage-2 burnout by substitution ("continuity"). stagejax instead gives every
  law its own parameters and links them; the feasible sets are the same.
* Mesh: Hermite-Simpson, compressed form, the same segments per phase, uniform in each phase. Adjacent
  phases share their junction node (stagejax keeps separate nodes plus continuity rows); the initial
  state is fixed through the bounds. Optionally multiple shooting with RK4 substeps (`--transcription
  shooting`), which is *not* stagejax's integrator (Tsit5), so its payload differs at coarse meshes.
* Scaling: the same reference magnitudes (R_E, radians, sqrt(mu/R_E), lift-off mass; time unit
  sqrt(R_E^3/mu)), recomputed here.
* Guess: by default stagejax's forward-simulated guess (`tp.guess()`, unpacked to physical units), so
  that all solvers start from the same point; `--guess own` builds an independent one by RK4 forward
  simulation of the same guessed laws (VLM1Guess values) in CasADi.
* Solver: IPOPT (MUMPS), exact Hessian by CasADi AD by default (`--hessian limited-memory` for L-BFGS).

Run:  python benchmarks/peers/casadi_vlm1.py --scenario 1 --segments 10
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

STATE_DIM = 9


# US Standard Atmosphere 1976 below 86 km, written again from the standard's constants (NOAA-S/T 76-1562):
# geopotential layer bases [m'], molecular-scale temperature gradients [K/m'].
_G0, _R0, _RSTAR, _M0, _GAMMA = 9.80665, 6356766.0, 8314.32, 28.9644, 1.4
_HB = (0.0, 11000.0, 20000.0, 32000.0, 47000.0, 51000.0, 71000.0)
_LB = (-6.5e-3, 0.0, 1.0e-3, 2.8e-3, 0.0, -2.8e-3, -2.0e-3)
_Z86 = 86000.0


def _layer_bases():
    gm = _G0 * _M0 / _RSTAR
    temps, pressures = [288.15], [101325.0]
    for j in range(len(_HB) - 1):
        dh = _HB[j + 1] - _HB[j]
        t_next = temps[j] + _LB[j] * dh
        if _LB[j] == 0.0:
            pressures.append(pressures[j] * math.exp(-gm * dh / temps[j]))
        else:
            pressures.append(pressures[j] * (temps[j] / t_next) ** (gm / _LB[j]))
        temps.append(t_next)
    return temps, pressures


def lower_atmosphere(z):
    """log(rho) and log(a) of US1976 for -5 <= z <= 86 km, in CasADi SX/MX (standard eqs. 18, 23, 33, 42, 50).

    Each layer's formula sees the altitude clamped into its own layer, so the unselected branches stay
    finite and so do their (zero-weighted) derivatives.
    """
    gm = _G0 * _M0 / _RSTAR
    tb, pb = _layer_bases()
    H = _R0 * z / (_R0 + z)
    tops = (*_HB[1:], _R0 * _Z86 / (_R0 + _Z86))
    log_p, t_m = None, None
    for j in reversed(range(len(_HB))):
        hj = ca.fmin(ca.fmax(H, _HB[j] if j > 0 else -1e5), tops[j])
        tj = tb[j] + _LB[j] * (hj - _HB[j])
        if _LB[j] == 0.0:
            lpj = math.log(pb[j]) - gm * (hj - _HB[j]) / tb[j]
        else:
            lpj = math.log(pb[j]) - gm / _LB[j] * ca.log(tj / tb[j])
        if log_p is None:
            log_p, t_m = lpj, tj
        else:
            inside = H < tops[j]
            log_p = ca.if_else(inside, lpj, log_p)
            t_m = ca.if_else(inside, tj, t_m)
    log_rho = log_p + math.log(_M0 / _RSTAR) - ca.log(t_m)
    log_a = 0.5 * ca.log(_GAMMA * _RSTAR * t_m / _M0)
    return log_rho, log_a


def _upper_interpolants():
    """Linear interpolants of log(rho) and log(a) from 86 to 1000 km, sampled from stagejax's us1976.

    stagejax interpolates the standard's high-altitude model linearly in log P and log rho between rows
    every 0.25/0.5/2.5/5 km; the 0.25 km grid here holds every row, so the interpolant is that same
    piecewise-linear function (log a = const + (log P - log rho) / 2 is piecewise linear on those rows too).
    """
    import jax.numpy as jnp

    from stagejax.physics import atmosphere

    z = np.arange(_Z86, 1_000_000.0 + 1.0, 250.0)
    atm = atmosphere.us1976(jnp.asarray(z))
    return (
        ca.interpolant("log_rho_up", "linear", [z], np.log(np.asarray(atm.density))),
        ca.interpolant("log_a_up", "linear", [z], np.log(np.asarray(atm.speed_of_sound))),
    )


def piecewise_linear(x, xs, ys):
    """Linear interpolation in a table, held constant beyond its ends, as a sum of ramps (SX friendly)."""
    slopes = np.diff(ys) / np.diff(xs)
    out = float(ys[0])
    previous = 0.0
    for xk, sk in zip(xs[:-1], slopes, strict=True):
        out = out + (sk - previous) * ca.fmax(x - float(xk), 0.0)
        previous = sk
    return out - previous * ca.fmax(x - float(xs[-1]), 0.0)


def monotone_cubic(x, xs, ys):
    """Fritsch-Carlson monotone cubic through (xs, ys), zero end slopes, held constant beyond the ends."""
    h = np.diff(xs)
    d = np.diff(ys) / h
    m = np.zeros(len(xs))
    for k in range(1, len(xs) - 1):
        if d[k - 1] * d[k] > 0:
            w1, w2 = 2 * h[k] + h[k - 1], h[k] + 2 * h[k - 1]
            m[k] = (w1 + w2) / (w1 / d[k - 1] + w2 / d[k])
    xc = ca.fmin(ca.fmax(x, float(xs[0])), float(xs[-1]))
    out = float(ys[-1])
    for k in reversed(range(len(xs) - 1)):
        t = (xc - float(xs[k])) / float(h[k])
        cubic = (
            (1 + 2 * t) * (1 - t) ** 2 * float(ys[k])
            + t * (1 - t) ** 2 * float(h[k] * m[k])
            + t**2 * (3 - 2 * t) * float(ys[k + 1])
            - t**2 * (1 - t) * float(h[k] * m[k + 1])
        )
        out = ca.if_else(xc < float(xs[k + 1]), cubic, out)
    return out


@dataclass
class Model:
    """Numbers of the model in plain floats / NumPy, read from the VehicleData."""

    mu: float
    radius: float
    j2: float
    omega: float
    g0: float
    thrust: np.ndarray
    isp: np.ndarray
    mp_ref: np.ndarray
    ms0: np.ndarray
    r: np.ndarray
    mc_ref: float
    sref: float
    mach: np.ndarray
    ca_table: np.ndarray
    ca_interpolation: str
    x0: np.ndarray
    target_altitude: float
    target_inclination: float
    phases: tuple
    stage_burn_times: tuple

    @classmethod
    def from_data(cls, data) -> Model:
        e, v, a = data.earth, data.vehicle, data.vehicle.aero
        site = data.launch_site
        R0 = float(e.radius) + float(site.altitude)
        lat0 = float(site.latitude)
        n = int(v.n_stages)
        x0 = np.zeros(6 + n)
        x0[:6] = [R0, float(site.longitude), lat0, 0.0, float(e.omega) * R0 * math.cos(lat0), 0.0]
        return cls(
            float(e.mu),
            float(e.radius),
            float(e.j2),
            float(e.omega),
            float(e.g0),
            np.asarray(v.thrust_vac, float),
            np.asarray(v.isp, float),
            np.asarray(v.mp_ref, float),
            np.asarray(v.ms0, float),
            np.asarray(v.r, float),
            float(v.mc_ref),
            float(a.sref),
            np.asarray(a.mach, float),
            np.asarray(a.ca, float),
            a.interpolation,
            x0,
            float(data.target.altitude),
            float(data.target.inclination),
            tuple(data.phases),
            tuple(data.stage_burn_times),
        )

    @property
    def v_unit(self) -> float:
        return math.sqrt(self.mu / self.radius)

    @property
    def time_unit(self) -> float:
        return math.sqrt(self.radius**3 / self.mu)


def make_rhs(model: Model, aero: bool, attached, burning) -> ca.Function:
    """SX Function (x[9], u[2], k[3], kc, log_rho_up, log_a_up) -> dx/dt of one phase.

    Paper Eq. 7 rates, Eq. 9 J2 gravity, vacuum thrust along the body axis, Eq. 12 axial force along -body
    axis with US1976 density and speed of sound at R - R_E (analytic below 86 km; above, the two upper
    interpolant values passed in), Eq. 14 mass flow, Eqs. 15-18 mass.
    """
    x = ca.SX.sym("x", STATE_DIM)
    u = ca.SX.sym("u", 2)
    k = ca.SX.sym("k", 3)
    kc = ca.SX.sym("kc")
    lr_up = ca.SX.sym("log_rho_up")
    la_up = ca.SX.sym("log_a_up")
    R, lat, vr, vl, vn = x[0], x[2], x[3], x[4], x[5]
    pitch, yaw = u[0], u[1]
    mp = k * model.mp_ref
    ms = model.ms0 + model.r * mp
    attached = np.asarray(attached, float)
    burning = np.asarray(burning, float)
    mass = ca.dot(ca.DM(attached), ms + mp - x[6:9]) + kc * model.mc_ref
    axis = ca.vertcat(ca.sin(pitch), ca.cos(pitch) * ca.cos(yaw), ca.cos(pitch) * ca.sin(yaw))
    force = float(np.dot(burning, model.thrust))
    if aero:
        h = R - model.radius
        lr_low, la_low = lower_atmosphere(h)
        below = h < _Z86
        log_rho = ca.if_else(below, lr_low, lr_up)
        log_a = ca.if_else(below, la_low, la_up)
        va = ca.vertcat(vr, vl - model.omega * R * ca.cos(lat), vn)
        va2 = ca.sumsqr(va)
        # The tiny offset keeps the derivative of |V_A| finite on the pad (V_A = 0); CA is flat there.
        mach = ca.sqrt(va2 + 1e-12) / ca.exp(log_a)
        table = monotone_cubic if model.ca_interpolation == "monotone-cubic" else piecewise_linear
        cax = table(mach, model.mach, model.ca_table)
        force = force - 0.5 * ca.exp(log_rho) * va2 * cax * model.sref
    ratio2 = (model.radius / R) ** 2
    g_scale = -model.mu / R**2
    g_up = g_scale * (1.0 + 1.5 * model.j2 * ratio2 * (1.0 - 3.0 * ca.sin(lat) ** 2))
    g_north = g_scale * 3.0 * model.j2 * ratio2 * ca.sin(lat) * ca.cos(lat)
    a = force / mass * axis
    fx, fy, fz = g_up + a[0], a[1], g_north + a[2]
    tan_lat = ca.tan(lat)
    rates = ca.vertcat(
        vr,
        vl / (R * ca.cos(lat)) - model.omega,
        vn / R,
        fx + (vn**2 + vl**2) / R,
        fy + (vl / R) * (vn * tan_lat - vr),
        fz - (vl**2 * tan_lat + vr * vn) / R,
        ca.DM(burning * model.thrust / (model.g0 * model.isp)),
    )
    return ca.Function("rhs", [x, u, k, kc, lr_up, la_up], [rates])


def make_air_path_angle(model: Model) -> ca.Function:
    """SX Function x -> pitch of the gravity turn: elevation of the air velocity above the horizontal."""
    x = ca.SX.sym("x", STATE_DIM)
    R, lat = x[0], x[2]
    east = x[4] - model.omega * R * ca.cos(lat)
    return ca.Function("gt", [x], [ca.atan2(x[3], ca.sqrt(east**2 + x[5] ** 2))])


@dataclass
class Built:
    """The NLP and what is needed to read its solution."""

    solver: object
    x0: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    outputs: ca.Function
    names: dict = field(default_factory=dict)
    build_s: float = 0.0
    n_x: int = 0
    n_g: int = 0
    guess_s: float = 0.0


def _stagejax_guess(scenario: str, segments: int, transcription: str):
    from stagejax.scenarios.vlm1 import vlm1_problem, vlm1_transcription
    from stagejax.transcription import transcribe

    problem = vlm1_problem(scenario)
    tp = transcribe(problem, vlm1_transcription(transcription, segments))
    traj = tp.unpack(tp.guess())
    return {
        "durations": np.asarray(traj.durations),
        "p": {k: float(v) for k, v in traj.p.items()},
        "law_params": [[np.asarray(a) for a in per] for per in traj.law_params],
        "states": [np.asarray(ph.x) for ph in traj.phases],
    }


def build(
    scenario: str = "1",
    segments: int = 10,
    transcription: str = "collocation",
    hessian: str = "exact",
    guess: str = "stagejax",
    tol: float = 1e-10,
    substeps: int = 4,
    verbose: bool = False,
    data=None,
    ipopt_options: dict | None = None,
) -> Built:
    """Build the VLM-1 NLP for IPOPT.

    Arguments:
        scenario: "nominal", "1" (k2 free) or "2" (k1, k2 free, mp1 + mp2 = mp_ref1 + mp_ref2).
        segments: segments per phase.
        transcription: "collocation" (Hermite-Simpson, compressed) or "shooting" (RK4, `substeps` steps
            per segment).
        hessian: "exact" or "limited-memory".
        guess: "stagejax" (tp.guess(), unpacked) or "own" (RK4 forward simulation here).
        tol: IPOPT tol.
        data: VehicleData (default: the packaged TOML).
        ipopt_options: extra IPOPT options ("tol", "max_iter", ...), prefixed with "ipopt." here.

    Returns:
        Built, with the build time (graph + nlpsol creation) in build_s.
    """
    from stagejax.scenarios.vehicle_data import load_vehicle_data

    t_build = time.perf_counter()
    data = load_vehicle_data() if data is None else data
    model = Model.from_data(data)
    upper = _upper_interpolants()
    P = len(model.phases)
    n_stages = 3
    free_sizing = {"nominal": (), "1": ("k2",), "2": ("k1", "k2")}[scenario]
    burn_ref = model.mp_ref * model.g0 * model.isp / model.thrust

    # -- decision variables (scaled) --------------------------------------------------------------
    w, w0, lbw, ubw = [], [], [], []
    names: dict[str, tuple[int, int]] = {}

    def var(name, size, lo, hi, init):
        s = ca.MX.sym(name, size)
        start = sum(int(v.numel()) for v in w)
        names[name] = (start, size)
        w.append(s)
        lbw.extend(np.broadcast_to(lo, size).tolist())
        ubw.extend(np.broadcast_to(hi, size).tolist())
        w0.extend(np.broadcast_to(init, size).tolist())
        return s

    guess_s = 0.0
    if guess == "stagejax":
        t_guess = time.perf_counter()
        g_in = _stagejax_guess(scenario, segments, transcription)
        guess_s = time.perf_counter() - t_guess
    elif guess == "own":
        g_in = None
    else:
        raise ValueError(f"guess must be 'stagejax' or 'own'; got {guess!r}.")

    # Durations: fixed where the table gives them, else free with stagejax's bounds.
    durations, t = [], 0.0
    guess_dur = []
    for i, row in enumerate(model.phases):
        if row.duration is not None:
            d = float(row.duration)
        elif row.t_end is not None:
            d = float(row.t_end) - t
        else:
            d = None
        if d is not None:
            durations.append(ca.MX(d))
            guess_dur.append(d)
        else:
            if row.burning > 0:
                lo, hi = 1.0, 4.0 * float(burn_ref[row.burning - 1])
                init = float(burn_ref[row.burning - 1])
            else:
                lo, hi, init = 1.0, 2000.0, 290.0
            if g_in is not None:
                init = float(g_in["durations"][i])
            tu = model.time_unit
            s = var(f"T{i}", 1, lo / tu, hi / tu, init / tu)
            durations.append(s * tu)
            guess_dur.append(init)
        t += guess_dur[-1]

    k_parts = []
    for name in ("k1", "k2", "k3"):
        if name in free_sizing:
            init = 1.0 if g_in is None else g_in["p"].get(name, 1.0)
            k_parts.append(var(name, 1, 0.2, 2.0, init))
        else:
            k_parts.append(ca.MX(1.0))
    k = ca.vertcat(*k_parts)
    kc = var("kc", 1, 0.0, 20.0, 1.0 if g_in is None else g_in["p"]["kc"])

    # Named angles, in order of first appearance; guesses from stagejax's law parameters or VLM1Guess.
    from stagejax.scenarios.vlm1 import VLM1Guess

    own = {n: math.radians(v) for n, v in VLM1Guess().angles_deg}
    angle_guess: dict[str, float] = {}
    for i, row in enumerate(model.phases):
        for c, (s, e) in enumerate([(row.pitch_start, row.pitch_end), (row.yaw_start, row.yaw_end)]):
            params = g_in["law_params"][i][c] if g_in is not None else None
            for pos, v in ((0, s), (1, e)):
                if isinstance(v, str) and v != "continuity" and v not in angle_guess:
                    angle_guess[v] = float(params[pos]) if params is not None else own[v]
    angles = {n: var(n, 1, -math.inf, math.inf, g) for n, g in angle_guess.items()}

    scale = np.array([model.radius, 1, 1, model.v_unit, model.v_unit, model.v_unit, 0, 0, 0])
    liftoff = float(np.sum(model.ms0 + model.r * model.mp_ref + model.mp_ref)) + model.mc_ref
    scale[6:] = liftoff

    # States: phases share their junction node; the first node is fixed to the initial state (bounds).
    N = segments
    X = []
    for i in range(P):
        nodes = N + 1 if i == 0 else N
        if g_in is not None:
            init = g_in["states"][i] / scale
            init = init if i == 0 else init[1:]
        else:
            init = np.tile(model.x0 / scale, (nodes, 1))
        lo = np.full((nodes, STATE_DIM), -math.inf)
        hi = np.full((nodes, STATE_DIM), math.inf)
        if i == 0:
            lo[0] = hi[0] = model.x0 / scale
        s = var(f"X{i}", nodes * STATE_DIM, lo.ravel(), hi.ravel(), init.ravel())
        Xi = ca.reshape(s, STATE_DIM, nodes)  # columns are nodes (CasADi is column-major)
        if i > 0:
            Xi = ca.horzcat(X[-1][:, -1], Xi)
        X.append(Xi)
    Xphys = [ca.diag(ca.DM(scale)) @ Xi for Xi in X]

    # -- control laws -------------------------------------------------------------------------------
    gt = make_air_path_angle(model)

    def value_token(v, prev_end_token):
        if isinstance(v, int | float):
            return ("num", float(v))
        if v == "continuity":
            return prev_end_token
        return ("name", v)

    def token_expr(tok):
        if tok[0] == "num":
            return ca.MX(tok[1])
        if tok[0] == "name":
            return angles[tok[1]]
        if tok[0] == "gt_at":  # the gravity-turn angle at a given state ("continuity" after a gravity turn)
            return gt(tok[1])
        raise AssertionError(tok)

    laws = []  # per phase, per channel: (kind, start token, end token)
    prev_end = [None, None]
    for i, row in enumerate(model.phases):
        per = []
        for law, s, e in [
            (row.pitch_law, row.pitch_start, row.pitch_end),
            (row.yaw_law, row.yaw_start, row.yaw_end),
        ]:
            if law == "gravity_turn":
                per.append(("gt", None, None))
                continue
            if law not in ("constant", "linear"):
                raise ValueError(f"unknown control law {law!r} in phase {row.name!r}.")
            st = value_token(s, prev_end[len(per)])
            en = value_token(e, st) if e is not None else st
            per.append((law, st, en))
        laws.append(per)
        for c in range(2):
            kind, st, en = per[c]
            prev_end[c] = ("gt_at", Xphys[i][:, -1]) if kind == "gt" else en

    def controls(i, taus, Xc):
        """(2, K) controls of phase i at normalised times taus (K,) (numbers or an MX row) and states Xc."""
        K = int(Xc.shape[1])
        tau_row = ca.DM(np.asarray(taus, float)).T if isinstance(taus, np.ndarray) else taus
        rows = []
        for kind, st, en in laws[i]:
            if kind == "gt":
                rows.append(gt.map(K)(Xc))
            elif kind == "constant":
                rows.append(ca.repmat(token_expr(st), 1, K))
            else:
                a, b = token_expr(st), token_expr(en)
                rows.append(a + (b - a) * tau_row)
        return ca.vertcat(*rows)

    # -- dynamics per phase, mapped over the points of a phase ---------------------------------------
    rhs, aero = [], []
    for row in model.phases:
        attached = np.zeros(n_stages)
        attached[[a - 1 for a in row.attached]] = 1.0
        burning = np.zeros(n_stages)
        if row.burning > 0:
            burning[row.burning - 1] = 1.0
        rhs.append(make_rhs(model, bool(row.aero), attached, burning))
        aero.append(bool(row.aero))

    def rates(i, Xc, Uc):
        K = int(Xc.shape[1])
        if aero[i]:
            h = Xc[0, :] - model.radius
            lr, la = upper[0].map(K)(h), upper[1].map(K)(h)
        else:
            lr = la = ca.DM.zeros(1, K)
        return rhs[i].map(K)(Xc, Uc, k, kc, lr, la)

    g, lbg, ubg = [], [], []

    def add(expr, lo, hi):
        g.append(expr)
        size = int(expr.numel())
        lbg.extend(np.broadcast_to(lo, size).tolist())
        ubg.extend(np.broadcast_to(hi, size).tolist())

    inv_scale = ca.diag(ca.DM(1.0 / scale))
    for i in range(P):
        T = durations[i]
        h = T / N
        Xi = Xphys[i]
        taus = np.linspace(0.0, 1.0, N + 1)
        if transcription == "collocation":
            F = rates(i, Xi, controls(i, taus, Xi))
            x0s, x1s, f0, f1 = Xi[:, :-1], Xi[:, 1:], F[:, :-1], F[:, 1:]
            xm = 0.5 * (x0s + x1s) + h / 8.0 * (f0 - f1)
            tm = 0.5 * (taus[:-1] + taus[1:])
            Fm = rates(i, xm, controls(i, tm, xm))
            defect = x1s - x0s - h / 6.0 * (f0 + 4.0 * Fm + f1)
        elif transcription == "shooting":
            x = Xi[:, :-1]
            dt = h / substeps
            dtau = 1.0 / (substeps * N)
            for q in range(substeps):
                tau = taus[:-1] + q * dtau

                def f(tau_, x_, i=i):
                    return rates(i, x_, controls(i, tau_, x_))

                k1_ = f(tau, x)
                k2_ = f(tau + dtau / 2, x + dt / 2 * k1_)
                k3_ = f(tau + dtau / 2, x + dt / 2 * k2_)
                k4_ = f(tau + dtau, x + dt * k3_)
                x = x + dt / 6.0 * (k1_ + 2 * k2_ + 2 * k3_ + k4_)
            defect = x - Xi[:, 1:]
        else:
            raise ValueError(f"transcription must be 'collocation' or 'shooting'; got {transcription!r}.")
        add(ca.vec(inv_scale @ defect), 0.0, 0.0)

    # Control continuity (paper Eq. 23) where adjacent laws meet at different symbols.
    for i in range(P - 1):
        for c in range(2):
            left, right = laws[i][c], laws[i + 1][c]
            if left[0] == "gt" and right[0] == "gt":
                continue  # both follow the same state: continuous through state continuity
            if right[0] != "gt" and right[1][0] == "gt_at":
                continue  # "continuity": the start *is* the previous end, by substitution
            if left[0] != "gt" and right[0] != "gt" and left[2][0] != "gt_at" and left[2] == right[1]:
                continue  # the same symbol or number
            xe = Xphys[i][:, -1]
            add(controls(i + 1, np.zeros(1), xe)[c] - controls(i, np.ones(1), xe)[c], 0.0, 0.0)

    # Final orbit (paper Eq. 21).
    xf = Xphys[-1][:, -1]
    Rf, latf, vrf, vlf, vnf = xf[0], xf[2], xf[3], xf[4], xf[5]
    speed = ca.sqrt(vrf**2 + vlf**2 + vnf**2)
    incl = ca.atan2(ca.sqrt(vnf**2 + (vlf * ca.sin(latf)) ** 2), vlf * ca.cos(latf))
    v_target = math.sqrt(model.mu / (model.radius + model.target_altitude))
    add((Rf - model.radius - model.target_altitude) / model.radius, 0.0, 0.0)
    add((speed - v_target) / model.v_unit, 0.0, 0.0)
    add(vrf / model.v_unit, 0.0, 0.0)
    add(incl - model.target_inclination, 0.0, 0.0)

    mp = k * ca.DM(model.mp_ref)
    if scenario == "2":
        add((mp[0] + mp[1] - model.mp_ref[0] - model.mp_ref[1]) / liftoff, 0.0, 0.0)
    # Burnt propellant <= loaded at each stage's last burning phase (paper Eq. 22), where not fixed.
    for stage in range(n_stages):
        burning_phases = [i for i, row in enumerate(model.phases) if row.burning == stage + 1]
        if burning_phases and model.stage_burn_times[stage] is None:
            i = burning_phases[-1]
            add((Xphys[i][6 + stage, -1] - mp[stage]) / liftoff, -math.inf, 0.0)

    wv = ca.vertcat(*w)
    gv = ca.vertcat(*g)
    nlp = {"x": wv, "f": -kc, "g": gv}
    opts = {
        "ipopt.tol": tol,
        "ipopt.max_iter": 3000,
        "ipopt.print_level": 5 if verbose else 0,
        "ipopt.hessian_approximation": hessian,
        "print_time": bool(verbose),
    }
    opts.update({f"ipopt.{key}": value for key, value in (ipopt_options or {}).items()})
    if hessian not in ("exact", "limited-memory"):
        raise ValueError(f"hessian must be 'exact' or 'limited-memory'; got {hessian!r}.")
    solver = ca.nlpsol("vlm1", "ipopt", nlp, opts)
    outputs = ca.Function(
        "outputs",
        [wv],
        [kc * model.mc_ref, mp, ca.vertcat(*durations), ca.horzcat(*Xphys)],
    )
    x0 = np.asarray(w0, float)
    if g_in is None:
        x0 = _own_guess(model, names, x0, scale, durations, wv, controls, rates, k, kc, N, P)
    build_s = time.perf_counter() - t_build - guess_s
    return Built(
        solver,
        x0,
        np.asarray(lbw, float),
        np.asarray(ubw, float),
        np.asarray(lbg, float),
        np.asarray(ubg, float),
        outputs,
        names,
        build_s,
        int(wv.numel()),
        int(gv.numel()),
        guess_s,
    )


def _own_guess(model, names, w0, scale, durations, wv, controls, rates, k, kc, N, P):
    """States of the guess by RK4 forward simulation (20 steps per segment) of the guessed laws.

    The angles are VLM1Guess's values as given: no fixed-point passes make the pitch continuous at the
    start of the gravity turn (stagejax does three), so this guess is rougher than stagejax's.
    """
    w = w0.copy()
    x = model.x0.copy()
    glob = ca.Function("glob", [wv], [ca.vertcat(*durations), k, kc])
    dur = np.asarray(glob(w)[0]).ravel()
    xs, tau_s = ca.MX.sym("x", STATE_DIM), ca.MX.sym("tau")
    steps = 20
    for i in range(P):
        rate = ca.Function("rate", [wv, tau_s, xs], [rates(i, xs, controls(i, tau_s, xs))])
        nodes = [x.copy()]
        h = dur[i] / (N * steps)
        dtau = 1.0 / (N * steps)
        for j in range(N):
            for q in range(steps):
                tau = (j + q / steps) / N

                def f(tau_, x_, rate=rate):
                    return np.asarray(rate(w, tau_, x_)).ravel()

                a = f(tau, x)
                b = f(tau + dtau / 2, x + h / 2 * a)
                c = f(tau + dtau / 2, x + h / 2 * b)
                d = f(tau + dtau, x + h * c)
                x = x + h / 6 * (a + 2 * b + 2 * c + d)
            nodes.append(x.copy())
        arr = np.asarray(nodes) / scale
        s, size = names[f"X{i}"]
        w[s : s + size] = (arr if i == 0 else arr[1:]).ravel(order="C")
    return w


def solve(built: Built, repeats: int = 1) -> dict:
    """Solve with IPOPT `repeats` times from the same guess; times are wall-clock of each solver call."""
    times, sol = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        sol = built.solver(x0=built.x0, lbx=built.lbx, ubx=built.ubx, lbg=built.lbg, ubg=built.ubg)
        times.append(time.perf_counter() - t)
    stats = built.solver.stats()
    payload, mp, durations, states = built.outputs(sol["x"])
    return {
        "payload_kg": float(payload),
        "mp1_kg": float(mp[0]),
        "mp2_kg": float(mp[1]),
        "durations_s": np.asarray(durations).ravel().tolist(),
        "iterations": int(stats["iter_count"]),
        "status": str(stats["return_status"]),
        "success": bool(stats["success"]),
        "build_s": built.build_s,
        "guess_s": built.guess_s,
        "solve_s": statistics.median(times),
        "solve_s_min": min(times),
        "solve_s_max": max(times),
        "n_x": built.n_x,
        "n_g": built.n_g,
        "x": np.asarray(sol["x"]).ravel(),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="1", choices=["nominal", "1", "2"])
    ap.add_argument("--segments", type=int, default=10)
    ap.add_argument("--transcription", default="collocation", choices=["collocation", "shooting"])
    ap.add_argument("--substeps", type=int, default=4, help="RK4 steps per shooting segment")
    ap.add_argument("--hessian", default="exact", choices=["exact", "limited-memory"])
    ap.add_argument("--guess", default="stagejax", choices=["stagejax", "own"])
    ap.add_argument("--tol", type=float, default=1e-10)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--verbose", action="store_true")
    ap.add_argument("--json", help="write the result to this file")
    args = ap.parse_args(argv)
    built = build(
        args.scenario,
        args.segments,
        args.transcription,
        args.hessian,
        args.guess,
        args.tol,
        args.substeps,
        args.verbose,
    )
    out = solve(built, args.repeats)
    out.pop("x")
    out.update(vars(args))
    print(
        f"CasADi {ca.__version__} + IPOPT ({args.hessian} Hessian, guess: {args.guess}), scenario "
        f"{args.scenario}, {args.transcription}, {args.segments} segments/phase: n_x={out['n_x']} "
        f"n_g={out['n_g']}\n"
        f"  payload {out['payload_kg']:.3f} kg  mp1 {out['mp1_kg']:.1f} kg  mp2 {out['mp2_kg']:.1f} kg  "
        f"iterations {out['iterations']}  status {out['status']}\n"
        f"  build {out['build_s']:.2f} s (+ guess {out['guess_s']:.1f} s)  "
        f"solve median {out['solve_s']:.3f} s "
        f"(min {out['solve_s_min']:.3f}, max {out['solve_s_max']:.3f}, {args.repeats} runs)"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
