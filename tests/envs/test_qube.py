"""Tests of the Quanser Qube-Servo 2 environment (:mod:`jmbrl.envs.qube`).

Independent references used here (see ``docs/environments.md``):

* the check values of §1.8–1.10 (rewards, linearisations, eigenvalues, single steps,
  controller numbers, end-to-end swing-up return);
* a test-only float64 plain-Python/NumPy transcription of §1.4–1.7 written from the spec
  (:func:`np_ctrl_step` and friends below; it never calls jmbrl);
* the equations of motion re-derived from the Lagrangian of §1.4 with autodiff;
* physics: conservation of energy and of the cyclic θ-momentum under an accurate ODE solver
  (``scipy.integrate.solve_ivp``), and the exact power-balance identity;
* symmetries of the model (mirror, 2π in α, θ-shift);
* the reset distribution's exact covariance, propagated through the transcription.
"""

from __future__ import annotations

import functools
import math
from decimal import Decimal

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from jmbrl.envs import qube, rollout

# ---------------------------------------------------------------------------------------
# Test-only float64 transcription of the spec (§1.3–1.7). Written from the text, not from
# jmbrl: physical constants from the table in §1.3, the 2x2 system solved with
# np.linalg.solve, the limiter in its "in effect" form (§1.5, last paragraph).
# ---------------------------------------------------------------------------------------
G, RM, KM, MR, LR, DR, MP, LP, DP = 9.81, 8.4, 0.042, 0.095, 0.085, 5e-6, 0.024, 0.129, 1e-6
JR = MR * LR**2 / 12.0
JP = MP * LP**2 / 12.0
C0 = JR + MP * LR**2
C1 = MP * LP**2 / 4.0
C2 = MP * LP * LR / 2.0
C3 = JP + MP * LP**2 / 4.0
C4 = MP * LP * G / 2.0
STATE_MAX = (2.0, 4.0 * math.pi, 30.0, 40.0)
PD_ZONE = 1.0 - math.cos(math.radians(10.0))


def np_accelerations(s, u, Dr=DR, Dp=DP, km=KM):
    """(θ̈, α̈) of §1.4 at state ``s`` and voltage ``u`` (float64)."""
    _, al, thd, ald = (float(v) for v in s)
    tau = km * (u - km * thd) / RM
    mass = np.array([[C0 + C1 * math.sin(al) ** 2, C2 * math.cos(al)], [C2 * math.cos(al), C3]])
    c_th = C1 * math.sin(2 * al) * thd * ald - C2 * math.sin(al) * ald**2
    c_al = -0.5 * C1 * math.sin(2 * al) * thd**2 + C4 * math.sin(al)
    rhs = np.array([tau - Dr * thd - c_th, -Dp * ald - c_al])
    return np.linalg.solve(mass, rhs)


def np_limiter(s, a):
    """Safety limiter of §1.5: push-back replaces the action past |θ| = 1.5 moving outward."""
    th, thd = float(s[0]), float(s[2])
    if th > 1.5 and thd > 0.0:
        cmd = -20.0 * min(th - 1.5, 0.25)
    elif th < -1.5 and thd < 0.0:
        cmd = 20.0 * min(-th - 1.5, 0.25)
    else:
        cmd = float(a)
    return min(max(cmd, -5.0), 5.0)


def np_substep(s, u, dt):
    """Semi-implicit Euler: both velocities from the old state, then positions (§1.5)."""
    th, al, thd, ald = (float(v) for v in s)
    thdd, aldd = np_accelerations(s, u)
    thd_new = thd + dt * thdd
    ald_new = ald + dt * aldd
    return np.array([th + dt * thd_new, al + dt * ald_new, thd_new, ald_new])


def np_ctrl_step(s, a, fs, fs_ctrl):
    """One control step: per substep, limiter on the current substep state, then a substep."""
    cmd = float("nan")
    for _ in range(fs // fs_ctrl):
        cmd = np_limiter(s, a)
        s = np_substep(s, cmd, 1.0 / fs)
    return s, cmd


def np_reset(s_sim, fs, fs_ctrl):
    """§1.7: one zero substep without limiter, then one zero control step with it."""
    s = np_substep(s_sim, 0.0, 1.0 / fs)
    return np_ctrl_step(s, 0.0, fs, fs_ctrl)[0]


def np_al_mod(al):
    return np.mod(al, 2.0 * np.pi) - np.pi


def np_original_reward(s, a, dt_ctrl):
    """§1.8: exp(-cost) dt_ctrl with the raw action."""
    th, al, thd, ald = s
    cost = np_al_mod(al) ** 2 + 5e-3 * ald**2 + 1e-1 * th**2 + 2e-2 * thd**2 + 3e-3 * a**2
    return np.exp(-cost) * dt_ctrl


def np_modified_reward(s, a):
    """§1.9: the thesis's reward, no dt factor."""
    th, al = s[0], s[1]
    r = (
        0.96 * (1 - np.abs(np_al_mod(al)) / np.pi) ** 2
        + 0.039 * (1 - np.abs(th) / 2.0) ** 2
        + 0.001 * (1 - np.abs(a) / 5.0) ** 2
    )
    return np.clip(r, 0.0, 1.0)


def np_energy(s):
    """T + V of §1.4 (V = 0 hanging at rest)."""
    _, al, thd, ald = s
    kin = (
        0.5 * (C0 + C1 * np.sin(al) ** 2) * thd**2 + C2 * np.cos(al) * thd * ald + 0.5 * C3 * ald**2
    )
    return kin + C4 * (1 - np.cos(al))


# ---------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------
def assert_printed(value, printed: str):
    """``value`` equals the spec's printed number to within one unit of its last digit."""
    tol = float(Decimal(10) ** Decimal(printed).as_tuple().exponent)
    assert abs(float(value) - float(printed)) <= tol, (float(value), printed, tol)


def assert_eigs_printed(eigs, expected):
    """Match each expected ``(re, im)`` (printed strings) to the nearest remaining eigenvalue."""
    remaining = list(np.asarray(eigs, dtype=complex))
    assert len(remaining) == len(expected)
    for re_s, im_s in expected:
        target = complex(float(re_s), float(im_s))
        i = int(np.argmin([abs(e - target) for e in remaining]))
        e = remaining.pop(i)
        assert_printed(e.real, re_s)
        assert_printed(e.imag, im_s)


def random_states(seed, n, limiter_fraction=0.5):
    """States over the whole box (and a bit beyond), with many in the limiter zone."""
    rng = np.random.default_rng(seed)
    hi = np.array([2.2, 4 * np.pi, 30.0, 40.0])
    x = rng.uniform(-hi, hi, size=(n, 4))
    m = int(n * limiter_fraction)
    # limiter zone: |θ| in (1.5, 2.2), both signs of θ (θ̇ already has both signs)
    x[:m, 0] = rng.choice([-1.0, 1.0], size=m) * rng.uniform(1.5, 2.2, size=m)
    # a few exact edge values of θ
    edges = np.array([1.5, -1.5, 1.75, -1.75, 1.6, -1.6, 2.0, -2.0])
    x[: len(edges), 0] = edges
    u = rng.uniform(-12.0, 12.0, size=n)
    u[:4] = [5.0, -5.0, 7.0, -7.0]
    return x, u


def env_state_at(env, x):
    """A brax State of ``env`` whose physical state is ``x`` (observation rebuilt)."""
    st = env.reset(jax.random.key(0))
    x = jnp.asarray(x, dtype=st.pipeline_state.dtype)
    return st.replace(pipeline_state=x, obs=qube.observe(env.params, x).astype(st.obs.dtype))


P500 = qube.params_for("Qube-500-v0")
P100 = qube.params_for("Qube-100-v0")


# ---------------------------------------------------------------------------------------
# 1. single-step check values
# ---------------------------------------------------------------------------------------
@pytest.mark.x64
def test_ode_and_substep_check_values():
    """ode and three u = 1 V substeps equal the float64 check values of spec §1.10."""
    p = P500
    f1 = qube.ode(p, jnp.array([0.1, 2.0, 0.5, -1.0]), jnp.array([1.5]))
    np.testing.assert_allclose(f1, [0.5, -1.0, 6.163665679, -101.251620171], rtol=1e-8, atol=0)
    f2 = qube.ode(p, jnp.array([0.0, np.pi / 2, 3.0, 4.0]), jnp.array([-5.0]))
    np.testing.assert_allclose(f2, [3.0, 4.0, -71.236657153, -114.099813713], rtol=1e-8, atol=0)

    expected = [
        (0.010190741979, 0.019792625049, 0.095370989546, -0.103687475661),
        (0.010591203536, 0.019368983003, 0.200230778678, -0.211821022881),
        (0.011200245772, 0.018730395889, 0.304521117961, -0.319293556964),
    ]
    x = jnp.array([0.01, 0.02, -0.01, 0.005])
    y = x
    for ref in expected:
        x = qube.sim_step(p, x, jnp.array([1.0]))
        y = qube.dynamics(p, y, jnp.array([1.0]))  # same: limiter inactive, 1 substep
        assert x.dtype == jnp.float64
        np.testing.assert_allclose(x, ref, rtol=1e-8, atol=0)
        np.testing.assert_allclose(y, ref, rtol=1e-8, atol=0)


# ---------------------------------------------------------------------------------------
# 2. transcription parity of the control step (limiter, substeps)
# ---------------------------------------------------------------------------------------
@pytest.mark.x64
@pytest.mark.parametrize("env_id", ["Qube-500-v0", "Qube-100-v0"])
def test_dynamics_matches_numpy_transcription(env_id):
    """qube.dynamics(_and_command) == float64 NumPy transcription of §1.4–1.5 on 10^4 pairs.

    Half the states lie in the limiter zone (|θ| > 1.5, both signs of θ and θ̇), actions
    reach ±12 V.
    """
    p = qube.params_for(env_id)
    fs, fs_ctrl, _ = qube.TIMINGS[env_id]
    x, u = random_states(1, 10_000)
    ref = [np_ctrl_step(xi, ui, fs, fs_ctrl) for xi, ui in zip(x, u)]
    ref_x = np.stack([r[0] for r in ref])
    ref_cmd = np.array([r[1] for r in ref])
    # the sample really exercises the limiter: pushing back, saturating and passing through
    assert np.sum(ref_cmd == -5.0) > 100 and np.sum(ref_cmd == 5.0) > 100
    assert np.sum((np.abs(ref_cmd) < 5.0) & (np.abs(x[:, 0]) > 1.5)) > 100

    got_x, got_cmd = jax.vmap(lambda xi, ui: qube.dynamics_and_command(p, xi, ui))(
        jnp.asarray(x), jnp.asarray(u)[:, None]
    )
    assert got_x.dtype == jnp.float64
    np.testing.assert_allclose(got_x, ref_x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got_cmd[:, 0], ref_cmd, rtol=1e-12, atol=1e-12)
    got_x2 = jax.vmap(lambda xi, ui: qube.dynamics(p, xi, ui))(
        jnp.asarray(x), jnp.asarray(u)[:, None]
    )
    np.testing.assert_array_equal(got_x2, got_x)


@pytest.mark.x64
@pytest.mark.compiled
def test_env_rollout_matches_numpy_transcription():
    """A 40-step QubeEnv roll-out (Qube-100, random actions up to ±9 V, start near the
    limiter) equals the NumPy transcription step by step, with pre-step original rewards.
    """
    env = qube.QubeEnv(P100)
    x0 = np.array([1.3, 0.4, 4.0, -3.0])
    actions = np.random.default_rng(3).uniform(-9.0, 9.0, size=(40, 1))

    def policy(key, obs, t):
        return jnp.asarray(actions)[t]

    traj = jax.jit(lambda s: rollout(env, policy, jax.random.key(0), 40, state=s))(
        env_state_at(env, x0)
    )
    s = x0
    states, rewards = [s], []
    for a in actions[:, 0]:
        rewards.append(np_original_reward(s, a, 0.01))
        s = np_ctrl_step(s, a, 200, 100)[0]
        states.append(s)
    assert any(abs(np.array(states)[:, 0]) > 1.5)  # the limiter was reached
    np.testing.assert_allclose(traj.states, np.stack(states), rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(traj.rewards, rewards, rtol=1e-10, atol=0)
    np.testing.assert_array_equal(traj.actions, actions)


# ---------------------------------------------------------------------------------------
# 3. linearisation
# ---------------------------------------------------------------------------------------
def _jac(p, x):
    a = jax.jacfwd(lambda z: qube.ode(p, z, jnp.zeros(1)))(jnp.asarray(x))
    b = jax.jacfwd(lambda v: qube.ode(p, jnp.asarray(x), v))(jnp.zeros(1))
    return np.asarray(a), np.asarray(b)[:, 0]


@pytest.mark.x64
def test_continuous_linearisation():
    """jacfwd(ode) at upright/down equals the analytic A, B of §1.10 (1e-9 relative, from
    the formulas with the §1.3 constants) and its printed entries and eigenvalues.
    """
    det = C0 * C3 - C2**2
    drp = DR + KM**2 / RM
    bu = KM / RM
    assert_printed(det, "1.3385743e-8")
    for alpha, sgn in ((np.pi, -1.0), (0.0, 1.0)):
        a, b = _jac(P500, [0.0, alpha, 0.0, 0.0])
        # analytic (sgn = cos α flips the coupling entries; α̈ gravity term sign is -cos α)
        ref_a = np.zeros((4, 4))
        ref_a[0, 2] = ref_a[1, 3] = 1.0
        ref_a[2, 1] = C2 * C4 / det
        ref_a[3, 1] = -sgn * C0 * C4 / det
        ref_a[2, 2] = -C3 * drp / det
        ref_a[3, 2] = sgn * C2 * drp / det
        ref_a[2, 3] = sgn * C2 * DP / det
        ref_a[3, 3] = -C0 * DP / det
        ref_b = np.array([0.0, 0.0, C3 * bu / det, -sgn * C2 * bu / det])
        np.testing.assert_allclose(a, ref_a, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(b, ref_b, rtol=1e-9, atol=1e-12)
        # printed numbers
        assert_printed(a[2, 1], "149.2751")
        assert_printed(abs(a[3, 1]), "261.6091")
        assert_printed(a[2, 2], "-2.138284")
        assert_printed(abs(a[3, 2]), "2.113420")
        assert_printed(abs(a[2, 3]), "9.8299e-3")
        assert_printed(a[3, 3], "-1.72271e-2")
        assert_printed(b[2], "49.72754")
        assert_printed(abs(b[3]), "49.14931")
        if alpha == np.pi:
            assert a[3, 1] > 0 and a[3, 2] < 0 and a[2, 3] < 0 and b[3] > 0
            expected = [("15.607058", "0"), ("0", "0"), ("-0.928373", "0"), ("-16.834196", "0")]
        else:
            assert a[3, 1] < 0 and a[3, 2] > 0 and a[2, 3] > 0 and b[3] < 0
            expected = [
                ("0", "0"),
                ("-0.936387", "0"),
                ("-0.609562", "16.127989"),
                ("-0.609562", "-16.127989"),
            ]
        assert_eigs_printed(np.linalg.eigvals(a), expected)
    assert_printed(math.sqrt(C4 / C3), "10.680")


@pytest.mark.x64
def test_discrete_linearisation():
    """jacfwd(dynamics) eigenvalues at upright/down and B_d at upright equal §1.10."""
    p = P500
    up = jnp.array([0.0, np.pi, 0.0, 0.0])
    down = jnp.zeros(4)
    a_up = jax.jacfwd(lambda z: qube.dynamics(p, z, jnp.zeros(1)))(up)
    a_dn = jax.jacfwd(lambda z: qube.dynamics(p, z, jnp.zeros(1)))(down)
    b_up = jax.jacfwd(lambda v: qube.dynamics(p, up, v))(jnp.zeros(1))[:, 0]
    assert_eigs_printed(
        np.linalg.eigvals(np.asarray(a_up)),
        [("1.031722", "0"), ("1", "0"), ("0.998143", "0"), ("0.966870", "0")],
    )
    assert_eigs_printed(
        np.linalg.eigvals(np.asarray(a_dn)),
        [("1", "0"), ("0.998127", "0"), ("0.998258", "0.032232"), ("0.998258", "-0.032232")],
    )
    for got, printed in zip(
        np.asarray(b_up), ["1.98910e-4", "1.96597e-4", "0.0994551", "0.0982986"]
    ):
        assert_printed(got, printed)


# ---------------------------------------------------------------------------------------
# 4. Lagrangian cross-derivation
# ---------------------------------------------------------------------------------------
def _lagrangian_accelerations(x, u):
    """q̈ from the Euler–Lagrange equations of L = T - V (§1.4) by autodiff."""

    def kinetic(q, qd):
        al = q[1]
        return (
            0.5 * (C0 + C1 * jnp.sin(al) ** 2) * qd[0] ** 2
            + C2 * jnp.cos(al) * qd[0] * qd[1]
            + 0.5 * C3 * qd[1] ** 2
        )

    def potential(q):
        return C4 * (1.0 - jnp.cos(q[1]))

    def lag(q, qd):
        return kinetic(q, qd) - potential(q)

    q, qd = x[:2], x[2:]
    mass = jax.hessian(kinetic, argnums=1)(q, qd)
    dl_dq = jax.grad(lag, argnums=0)(q, qd)
    mixed = jax.jacfwd(jax.grad(lag, argnums=1), argnums=0)(q, qd)  # ∂/∂q (∂L/∂q̇)
    tau = KM * (u[0] - KM * qd[0]) / RM
    forces = jnp.stack([tau - DR * qd[0], -DP * qd[1]])
    return jnp.linalg.solve(mass, forces + dl_dq - mixed @ qd)


@pytest.mark.x64
@pytest.mark.slow
def test_accelerations_match_euler_lagrange():
    """qube.accelerations == q̈ from autodiff Euler–Lagrange of §1.4's T and V (1e-10)."""
    x, u = random_states(4, 200, limiter_fraction=0.0)
    x, u = jnp.asarray(x), jnp.asarray(u)[:, None]
    ref = jax.vmap(_lagrangian_accelerations)(x, u)
    got = jax.vmap(lambda xi, ui: qube.accelerations(P500, xi, ui))(x, u)
    scale = np.max(np.abs(np.asarray(ref)), axis=0)
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12 * scale.max())
    # the mass matrix of the Hessian is the one of §1.4 (symmetric +c2 cos α off-diagonals)
    al = 0.7
    mass = jax.hessian(
        lambda qd: 0.5 * (C0 + C1 * jnp.sin(al) ** 2) * qd[0] ** 2
        + C2 * jnp.cos(al) * qd[0] * qd[1]
        + 0.5 * C3 * qd[1] ** 2
    )(jnp.zeros(2))
    np.testing.assert_allclose(
        mass, [[C0 + C1 * np.sin(al) ** 2, C2 * np.cos(al)], [C2 * np.cos(al), C3]], rtol=1e-14
    )


# ---------------------------------------------------------------------------------------
# 5. conservation laws and power balance
# ---------------------------------------------------------------------------------------
@pytest.mark.x64
def test_energy_function_matches_spec():
    """qube.energy == T + V of §1.4 (test transcription) at random states; 0 hanging at rest."""
    x, _ = random_states(5, 200, limiter_fraction=0.0)
    got = jax.vmap(lambda xi: qube.energy(P500, xi))(jnp.asarray(x))
    np.testing.assert_allclose(got, np_energy(x.T), rtol=1e-12, atol=1e-15)
    assert float(qube.energy(P500, jnp.zeros(4))) == 0.0
    np.testing.assert_allclose(qube.energy(P500, jnp.array([0.0, np.pi, 0, 0])), 2 * C4, rtol=1e-14)


@pytest.mark.x64
@pytest.mark.compiled
def test_energy_and_momentum_conserved_by_ode():
    """Without damping, motor and input, solve_ivp(DOP853) of qube.ode conserves qube.energy
    (relative drift ≤ 1e-8) and the cyclic momentum p_θ (drift ≤ 1e-11 kg m²/s absolute,
    ≤ 1e-8 relative: the solver's rtol of 1e-10 accumulated; measured ≈ 1e-12 / 1e-9) over 6 s.
    """
    p = P500.replace(Dr=0.0, Dp=0.0, km=0.0)
    f = jax.jit(lambda x: qube.ode(p, x, jnp.zeros(1)))
    e_fn = jax.jit(jax.vmap(lambda x: qube.energy(p, x)))
    x0 = np.array([0.0, 2.0, 3.0, -1.0])
    sol = solve_ivp(
        lambda t, x: np.asarray(f(jnp.asarray(x))),
        (0.0, 6.0),
        x0,
        method="DOP853",
        rtol=1e-10,
        atol=1e-12,
        t_eval=np.linspace(0.0, 6.0, 601),
    )
    assert sol.success
    xs = sol.y.T
    # the motion is non-trivial: the pendulum swings through large angles, the arm turns
    assert np.ptp(xs[:, 1]) > 2.0 and np.ptp(xs[:, 0]) > 1.0
    e = np.asarray(e_fn(jnp.asarray(xs)))
    assert np.max(np.abs(e / e[0] - 1.0)) <= 1e-8
    al, thd, ald = xs[:, 1], xs[:, 2], xs[:, 3]
    p_th = (C0 + C1 * np.sin(al) ** 2) * thd + C2 * np.cos(al) * ald
    assert abs(p_th[0]) > 5e-4
    assert np.max(np.abs(p_th - p_th[0])) <= 1e-11
    assert np.max(np.abs(p_th / p_th[0] - 1.0)) <= 1e-8


@pytest.mark.x64
def test_power_balance_identity():
    """d/dt(T+V) along qube.ode == τθ̇ − Dr θ̇² − Dp α̇² (damping and motor on), and
    dp_θ/dt == 0 when τ ≡ 0 and Dr = 0 (§5.3), at random states and voltages.
    """
    x, u = random_states(6, 1000, limiter_fraction=0.0)
    x, u = jnp.asarray(x), jnp.asarray(u)[:, None]
    p = P500.replace(Dr=0.01, Dp=0.003)  # make the damping terms visible

    def power(xi, ui):
        return jax.jvp(lambda z: qube.energy(p, z), (xi,), (qube.ode(p, xi, ui),))[1]

    got = jax.vmap(power)(x, u)
    thd, ald = np.asarray(x[:, 2]), np.asarray(x[:, 3])
    tau = KM * (np.asarray(u[:, 0]) - KM * thd) / RM
    ref = tau * thd - 0.01 * thd**2 - 0.003 * ald**2
    # scale: the largest individual term of d/dt(T+V), so cancellation does not hide errors
    grad_e = jax.vmap(jax.grad(lambda z: qube.energy(p, z)))(x)
    f = jax.vmap(lambda xi, ui: qube.ode(p, xi, ui))(x, u)
    scale = np.max(np.abs(np.asarray(grad_e) * np.asarray(f)), axis=1)
    np.testing.assert_array_less(np.abs(np.asarray(got) - ref), 1e-12 * scale + 1e-15)

    p0 = P500.replace(Dr=0.0, Dp=0.003, km=0.0)

    def p_theta(z):
        return (C0 + C1 * jnp.sin(z[1]) ** 2) * z[2] + C2 * jnp.cos(z[1]) * z[3]

    dp = jax.vmap(lambda xi, ui: jax.jvp(p_theta, (xi,), (qube.ode(p0, xi, ui),))[1])(x, u)
    mom_scale = np.max(
        np.abs(
            np.asarray(jax.vmap(jax.grad(p_theta))(x))
            * np.asarray(jax.vmap(lambda xi, ui: qube.ode(p0, xi, ui))(x, u))
        ),
        axis=1,
    )
    np.testing.assert_array_less(np.abs(np.asarray(dp)), 1e-12 * mom_scale + 1e-15)


# ---------------------------------------------------------------------------------------
# 6. limiter
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "theta, theta_dot, action, expected",
    [
        (1.6, 0.5, 3.0, -2.0),  # pushes back, replacing the action
        (1.6, 0.5, -4.0, -2.0),
        (1.8, 0.5, 3.0, -5.0),  # saturated
        (1.8, 0.5, -7.0, -5.0),
        (1.6, -0.5, 3.3, 3.3),  # moving inward: pass through
        (1.6, 0.0, 3.3, 3.3),  # at rest: pass through (strict θ̇ > 0)
        (1.6, -0.5, 7.0, 5.0),  # pass through, clipped
        (1.4, 0.5, -6.0, -5.0),  # inside the safe range: clipped action
        (-1.6, -0.5, -3.0, 2.0),  # mirror images
        (-1.8, -0.5, -3.0, 5.0),
        (-1.6, 0.5, -3.3, -3.3),
        (-1.6, 0.5, -7.0, -5.0),
        (-1.8, -0.5, 9.0, 5.0),
    ],
)
def test_limiter_values(theta, theta_dot, action, expected):
    """Limiter values of §1.5 / §5.8 (−20(θ−1.5) V, −5 V beyond 1.75, mirror, clip ±5), and
    env.step reports the same command in info["u_applied"].
    """
    x = jnp.array([theta, 0.3, theta_dot, 0.0])
    got = qube.limiter(P500, x, jnp.array([action]))
    assert got.shape == (1,)
    np.testing.assert_allclose(got, [expected], rtol=1e-6, atol=1e-6)
    assert np_limiter(np.asarray(x, dtype=np.float64), action) == pytest.approx(expected)
    env = qube.QubeEnv(P500)
    nxt = env.step(env_state_at(env, x), jnp.array([action]))
    np.testing.assert_allclose(nxt.info["u_applied"], [expected], rtol=1e-6, atol=1e-6)


# ---------------------------------------------------------------------------------------
# 7. reward timing, raw action, done semantics, reference values
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["original", "modified"])
def test_step_reward_uses_pre_step_state_and_raw_action(kind):
    """env.step's reward is §1.8/§1.9 on the pre-step state and the raw action (test formula),
    not on the post-step state; 7 V and 5 V give the same next state but different rewards.
    """
    env = qube.QubeEnv(qube.params_for("Qube-500-v0", kind))
    ref = (
        (lambda s, a: np_original_reward(s, a, 0.002)) if kind == "original" else np_modified_reward
    )
    x = np.array([0.3, 2.5, 5.0, -8.0])
    st = env_state_at(env, x)
    n5 = env.step(st, jnp.array([5.0]))
    n7 = env.step(st, jnp.array([7.0]))
    x5 = np.asarray(n5.pipeline_state, dtype=np.float64)
    np.testing.assert_allclose(n5.reward, ref(x, 5.0), rtol=1e-5)
    np.testing.assert_allclose(n7.reward, ref(x, 7.0), rtol=1e-5)
    assert abs(ref(x5, 5.0) - ref(x, 5.0)) > 1e-3 * abs(ref(x, 5.0))  # post-step differs
    # the raw 7 V enters the reward: -3e-3 (49 - 25) in the cost, +0.001 (1 - 7/5)^2 modified
    delta = ref(x, 5.0) * (np.exp(-3e-3 * 24.0) - 1.0) if kind == "original" else 0.001 * 0.16
    np.testing.assert_allclose(float(n7.reward) - float(n5.reward), delta, rtol=2e-2)
    np.testing.assert_array_equal(n5.pipeline_state, n7.pipeline_state)
    np.testing.assert_allclose(
        n5.pipeline_state, np_ctrl_step(x, 5.0, 500, 500)[0], rtol=1e-5, atol=1e-6
    )
    np.testing.assert_array_equal(n7.info["u_applied"], [5.0])


def test_done_is_flagged_one_step_late():
    """§1.5/§1.6: done uses the pre-step state (inclusive box), so the step that leaves the box
    returns done = False and the next one done = True.
    """
    env = qube.QubeEnv(P500)
    x = np.array([1.999, 0.5, 20.0, 0.0])
    s1 = env.step(env_state_at(env, x), jnp.array([0.0]))
    x1 = np.asarray(s1.pipeline_state)
    assert np.any(np.abs(x1) > np.array(STATE_MAX))  # left the box ...
    assert float(s1.done) == 0.0  # ... but done is not yet set
    s2 = env.step(s1, jnp.array([0.0]))
    assert float(s2.done) == 1.0
    # the box is inclusive
    on_edge = env.step(env_state_at(env, [2.0, 0.0, -30.0, 40.0]), jnp.array([0.0]))
    assert float(on_edge.done) == 0.0
    assert bool(qube.terminated(P500, jnp.array([0.0, 0.0, 0.0, 40.01])))
    assert bool(qube.terminated(P500, jnp.array([0.0, -4.0 * np.pi - 0.01, 0.0, 0.0])))


@pytest.mark.x64
def test_reward_reference_values():
    """Canonical rewards of §1.8 and §1.9, through env.step (pre-step state)."""
    orig = qube.QubeEnv(qube.params_for("Qube-500-v0", "original"))
    mod = qube.QubeEnv(qube.params_for("Qube-500-v0", "modified"))

    def r(env, x, a):
        return float(env.step(env_state_at(env, x), jnp.array([a])).reward)

    up, down = [0.0, np.pi, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]
    assert r(orig, up, 0.0) == pytest.approx(0.002, rel=1e-12)
    assert r(orig, [0.0, -np.pi, 0.0, 0.0], 0.0) == pytest.approx(0.002, rel=1e-12)
    assert r(orig, [0.0, 3 * np.pi, 0.0, 0.0], 0.0) == pytest.approx(0.002, rel=1e-9)
    assert r(orig, down, 0.0) == pytest.approx(0.002 * math.exp(-(math.pi**2)), rel=1e-12)
    assert_printed(r(orig, down, 0.0), "1.0345e-7")
    assert r(mod, up, 0.0) == pytest.approx(1.0, rel=1e-12)
    assert r(mod, down, 0.0) == pytest.approx(0.04, rel=1e-12)
    assert r(mod, down, 5.0) == pytest.approx(0.039, rel=1e-12)
    assert r(mod, down, -5.0) == pytest.approx(0.039, rel=1e-12)
    # random states: pure functions == test formulas
    x, u = random_states(7, 500)
    xj, uj = jnp.asarray(x), jnp.asarray(u)[:, None]
    ro = jax.vmap(lambda a, b: qube.original_reward(P500, a, b))(xj, uj)
    rm = jax.vmap(lambda a, b: qube.modified_reward(P500, a, b))(xj, uj)
    np.testing.assert_allclose(ro, np_original_reward(x.T, u, 0.002), rtol=1e-10, atol=0)
    np.testing.assert_allclose(rm, np_modified_reward(x.T, u), rtol=1e-10, atol=1e-14)


# ---------------------------------------------------------------------------------------
# 8. reset
# ---------------------------------------------------------------------------------------
def _reset_jacobian(fs, fs_ctrl):
    """Jacobian at 0 of the (nearly linear) reset map of the transcription, central FD."""
    h = 1e-6
    cols = [
        (np_reset(h * e, fs, fs_ctrl) - np_reset(-h * e, fs, fs_ctrl)) / (2 * h) for e in np.eye(4)
    ]
    return np.stack(cols, axis=1)


def test_reset_statistics():
    """2e4 reset states: mean 0 and std == exact std of the transcribed reset map applied to
    0.01 N(0, I) (within 5 standard errors). §5.8's (0.0100, 0.0099, 0.0116, 0.0144) are
    themselves estimates from a 2e4 sample, so they are compared with the exact std to within
    their rounding plus 3 standard errors of such a sample.
    """
    n = 20_000
    keys = jax.random.split(jax.random.key(8), n)
    xs = np.asarray(jax.vmap(lambda k: qube.sample_initial_state(P500, k))(keys), dtype=np.float64)
    jac = _reset_jacobian(500, 500)
    exact_std = np.sqrt(np.diag(1e-4 * jac @ jac.T))
    se_mean = exact_std / np.sqrt(n)
    se_std = exact_std / np.sqrt(2 * n)
    for got, se, printed in zip(exact_std, se_std, ["0.0100", "0.0099", "0.0116", "0.0144"]):
        assert abs(got - float(printed)) <= 0.5e-4 + 3 * se
    np.testing.assert_array_less(np.abs(xs.mean(axis=0)), 5 * se_mean)
    np.testing.assert_array_less(np.abs(xs.std(axis=0) - exact_std), 5 * se_std)
    # the velocities really widened (i.e. the two substeps were taken)
    assert xs[:, 3].std() > 0.0135


@pytest.mark.x64
@pytest.mark.parametrize("env_id", ["Qube-500-v0", "Qube-100-v0"])
def test_reset_recipe(env_id):
    """sample_initial_state(key) and env.reset(key) == transcription of §1.7 (one zero substep
    without limiter, one zero control step with it) applied to 0.01 * normal(key, (4,)).
    """
    p = qube.params_for(env_id)
    fs, fs_ctrl, _ = qube.TIMINGS[env_id]
    env = qube.QubeEnv(p)
    for i in range(5):
        key = jax.random.key(100 + i)
        s_sim = np.asarray(0.01 * jax.random.normal(key, (4,)), dtype=np.float64)
        ref = np_reset(s_sim, fs, fs_ctrl)
        got = qube.sample_initial_state(p, key)
        assert got.dtype == jnp.float64
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-16)
        st = env.reset(key)
        np.testing.assert_allclose(st.pipeline_state, ref, rtol=1e-12, atol=1e-16)
        np.testing.assert_allclose(
            st.obs,
            [np.cos(ref[0]), np.sin(ref[0]), np.cos(ref[1]), np.sin(ref[1]), ref[2], ref[3]],
            rtol=1e-12,
            atol=1e-16,
        )
        # not a draw with a different number of substeps
        if fs != fs_ctrl:  # one substep in the control step instead of fs / fs_ctrl
            fewer = np_ctrl_step(np_substep(s_sim, 0.0, 1.0 / fs), 0.0, fs, fs)[0]
        else:  # no control step after the zero substep
            fewer = np_substep(s_sim, 0.0, 1.0 / fs)
        assert np.max(np.abs(fewer - ref)) > 1e-8


# ---------------------------------------------------------------------------------------
# 9. symmetries
# ---------------------------------------------------------------------------------------
@pytest.mark.x64
@pytest.mark.parametrize("env_id", ["Qube-500-v0", "Qube-100-v0"])
def test_symmetries(env_id):
    """§5.7: ode and dynamics are odd (incl. limiter zone), rewards even under (s,a)->(-s,-a)
    away from the mod branch cut, dynamics and rewards 2π-periodic in α, ode θ-shift invariant.
    """
    p = qube.params_for(env_id)
    x, u = random_states(9, 4000)
    xj, uj = jnp.asarray(x), jnp.asarray(u)[:, None]
    ode = jax.vmap(lambda a, b: qube.ode(p, a, b))
    dyn = jax.vmap(lambda a, b: qube.dynamics(p, a, b))
    np.testing.assert_allclose(ode(-xj, -uj), -ode(xj, uj), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(dyn(-xj, -uj), -dyn(xj, uj), rtol=1e-13, atol=1e-13)

    away = np.abs(np.abs(np_al_mod(x[:, 1])) - np.pi) > 1e-3
    assert away.sum() > 3900
    for kind in ("original", "modified"):
        pk = qube.params_for(env_id, kind)
        rew = jax.vmap(functools.partial(qube.reward, pk))
        r0 = np.asarray(rew(xj, uj))
        np.testing.assert_allclose(
            np.asarray(rew(-xj, -uj))[away], r0[away], rtol=1e-10, atol=1e-300
        )
        shift = jnp.array([0.0, 2 * np.pi, 0.0, 0.0])
        np.testing.assert_allclose(
            np.asarray(rew(xj + shift, uj))[away], r0[away], rtol=1e-9, atol=1e-300
        )

    shift = jnp.array([0.0, 2 * np.pi, 0.0, 0.0])
    np.testing.assert_allclose(ode(xj + shift, uj), ode(xj, uj), rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(dyn(xj + shift, uj), dyn(xj, uj) + shift, rtol=1e-11, atol=1e-11)
    th_shift = jnp.array([0.37, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(ode(xj + th_shift, uj), ode(xj, uj), rtol=1e-13, atol=1e-13)


# ---------------------------------------------------------------------------------------
# 10. swing-up controller
# ---------------------------------------------------------------------------------------
@pytest.mark.x64
def test_pd_closed_loop_eigenvalues():
    """§1.10: the PD law on the upright linearisation has eigenvalues −17.2045 ± 14.6893j and
    −2.1597 ± 2.5337j (discrete |eig| 0.96467, 0.99567), both with the spec's gains and with
    the closed loop through qube.swing_up_policy itself.
    """
    up = jnp.array([0.0, np.pi, 0.0, 0.0])
    a, b = _jac(P500, up)
    k = np.array([-1.0, 20.0, -0.5, 1.25])
    expected = [
        ("-17.2045", "14.6893"),
        ("-17.2045", "-14.6893"),
        ("-2.1597", "2.5337"),
        ("-2.1597", "-2.5337"),
    ]
    assert_eigs_printed(np.linalg.eigvals(a - np.outer(b, k)), expected)

    def closed(z):
        return qube.ode(P500, z, qube.swing_up_policy(P500, qube.observe(P500, z)))

    a_cl = np.asarray(jax.jacfwd(closed)(up))
    assert_eigs_printed(np.linalg.eigvals(a_cl), expected)

    def closed_d(z):
        return qube.dynamics(P500, z, qube.swing_up_policy(P500, qube.observe(P500, z)))

    mags = np.sort(np.abs(np.linalg.eigvals(np.asarray(jax.jacfwd(closed_d)(up)))))
    for m, printed in zip(mags, ["0.96467", "0.96467", "0.99567", "0.99567"]):
        assert_printed(m, printed)


def test_swing_up_energy_law():
    """Outside the PD zone the policy is −(Rm/km) Mr Lr sat5(25 (0.04 − E) sign(α̇ cos α)),
    E = ½Jp α̇² + ½Mp g Lp (1 − cos α) (§1.10), checked against the test's formula.
    """
    x, _ = random_states(10, 300, limiter_fraction=0.0)
    obs = jax.vmap(lambda z: qube.observe(P500, z))(jnp.asarray(x, dtype=jnp.float32))
    got = np.asarray(jax.vmap(lambda o: qube.swing_up_policy(P500, o))(obs))[:, 0]
    al, thd, ald = x[:, 1], x[:, 2], x[:, 3]
    th = x[:, 0]
    e = 0.5 * JP * ald**2 + 0.5 * MP * G * LP * (1 - np.cos(al))
    acc = np.clip(25.0 * (0.04 - e) * np.sign(ald * np.cos(al)), -5, 5)
    u_e = -RM / KM * MR * LR * acc
    th_w = np.arctan2(np.sin(th), np.cos(th))
    al_w = np.arctan2(np.sin(al), np.cos(al))
    u_pd = -(-1.0 * th_w + 20.0 * np_al_mod(al_w) - 0.5 * thd + 1.25 * ald)
    in_zone = np.abs(1 + np.cos(al)) < PD_ZONE
    ref = np.where(in_zone, u_pd, u_e)
    np.testing.assert_allclose(got, ref, rtol=2e-4, atol=2e-4)


@pytest.mark.compiled
@pytest.mark.parametrize(
    "x64", [pytest.param(True, marks=pytest.mark.x64), False], ids=["f64", "f32"]
)
def test_swing_up_end_to_end(x64):
    """§1.10 end-to-end: SwingUpCtrl through QubeEnv (Qube-500) from s_sim = (0, 0.01, 0, 0)
    plus the reset recipe enters ±10° of upright within 3000 steps, stays there, never sets
    done, and its original return is in the spec's loose band 1.9–2.05 (ref ≈ 2.011); the
    modified return (test formula on the same trajectory) is near the spec's ≈ 1308.8.
    """
    env = qube.QubeEnv(P500)
    x0 = np_reset(np.array([0.0, 0.01, 0.0, 0.0]), 500, 500)
    start = env_state_at(env, x0)

    def policy(key, obs, t):
        return qube.swing_up_policy(env.params, obs)

    traj = jax.jit(lambda s: rollout(env, policy, jax.random.key(0), 3000, state=s))(start)
    states = np.asarray(traj.states, dtype=np.float64)
    dev = np.abs(np_al_mod(states[:, 1]))
    near = dev < math.radians(10.0)
    assert near.any(), "never entered ±10° of upright"
    first = int(np.argmax(near))
    assert np.all(near[first:]), f"left ±10° after entering at step {first}"
    assert float(np.max(np.asarray(traj.dones))) == 0.0
    ret = float(np.sum(np.asarray(traj.rewards, dtype=np.float64)))
    ret_mod = float(np.sum(np_modified_reward(states[:-1].T, np.asarray(traj.actions)[:, 0])))
    print(
        f"swing-up ({'f64' if x64 else 'f32'}): enters at step {first}, original return {ret:.4f}, "
        f"modified return {ret_mod:.1f}"
    )
    assert 1.9 <= ret <= 2.05, ret
    # own reward formula on the trajectory agrees with the env's rewards
    np.testing.assert_allclose(
        ret,
        np.sum(np_original_reward(states[:-1].T, np.asarray(traj.actions)[:, 0], 0.002)),
        rtol=1e-4,
    )
    assert 1250.0 <= ret_mod <= 1370.0, ret_mod


# ---------------------------------------------------------------------------------------
# 11. timing variants and argument errors
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "env_id, fs, fs_ctrl, horizon",
    [
        ("Qube-100-v0", 200, 100, 600),
        ("Qube-250-v0", 250, 250, 1500),
        ("Qube-500-v0", 500, 500, 3000),
    ],
)
def test_timing_variants(env_id, fs, fs_ctrl, horizon):
    """§1.1 registrations: fs / fs_ctrl / horizon, dt, substeps, and dt_ctrl in the original
    reward (upright at rest with a = 0 gives exactly dt_ctrl per step; the modified reward has
    no dt factor).
    """
    p = qube.params_for(env_id)
    assert (p.fs, p.fs_ctrl, p.horizon) == (fs, fs_ctrl, horizon)
    assert p.n_sim_per_ctrl == fs // fs_ctrl
    assert p.dt_sim == pytest.approx(1.0 / fs) and p.dt_ctrl == pytest.approx(1.0 / fs_ctrl)
    env = qube.QubeEnv(p)
    assert env.dt == pytest.approx(1.0 / fs_ctrl) and env.horizon == horizon
    r = env.step(env_state_at(env, [0.0, np.pi, 0.0, 0.0]), jnp.array([0.0])).reward
    np.testing.assert_allclose(r, 1.0 / fs_ctrl, rtol=1e-6)
    pm = qube.params_for(env_id, "modified")
    np.testing.assert_allclose(
        qube.reward(pm, jnp.array([0.0, np.pi, 0, 0]), jnp.zeros(1)), 1.0, rtol=1e-6
    )
    assert pm.reward_kind == "modified" and p.reward_kind == "original"


def test_invalid_arguments_raise():
    """Unknown ids / reward kinds / timings raise ValueError naming the valid options."""
    with pytest.raises(ValueError) as err:
        qube.params_for("Qube-999-v0")
    for name in ("Qube-100-v0", "Qube-250-v0", "Qube-500-v0"):
        assert name in str(err.value)
    with pytest.raises(ValueError) as err:
        qube.params_for("Qube-500-v0", "shaped")
    assert "original" in str(err.value) and "modified" in str(err.value)
    with pytest.raises(ValueError):
        qube.QubeParams(fs=500, fs_ctrl=300)  # not a multiple
    with pytest.raises(ValueError):
        qube.QubeParams(fs=40, fs_ctrl=40)  # below 50 Hz


def test_params_check_names_every_bad_constant_and_keeps_traced_ones():
    """Reference: the inputs. A bad constant is refused with its name (all of them in one
    message); vmapping over a batch of pendulum masses (tracers inside) is not."""
    with pytest.raises(ValueError, match=r"QubeParams: Mr=-0.095 must be a finite number > 0; "
                                         r"Lr=nan must be a finite number > 0"):  # fmt: skip
        qube.QubeParams(Mr=-0.095, Lr=float("nan"))
    with pytest.raises(ValueError, match=r"cost_weights=\(1.0,\) must have shape \[5\]"):
        qube.QubeParams(cost_weights=(1.0,))
    base = qube.params_for("Qube-100-v0")
    x, u = jnp.array([0.1, 2.0, 0.5, -1.0]), jnp.array([1.5])
    masses = jnp.linspace(0.02, 0.03, 3)
    out = jax.vmap(lambda m: qube.dynamics(base.replace(Mp=m), x, u))(masses)
    assert out.shape == (3, 4) and bool(jnp.all(jnp.isfinite(out)))
    with pytest.raises(ValueError, match=r"qube.sim_step: x must have shape \[4\]"):
        qube.sim_step(base, x[:3], u)
