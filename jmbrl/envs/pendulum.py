"""The thesis pendulum and gymnasium's ``Pendulum-v1`` as pure functions and a brax ``Env``.

State ``x = (theta, theta_dot)`` with **theta = 0 upright** and theta = pi hanging down;
angles are never wrapped. Action ``u = (torque,)``. One step (semi-implicit Euler)::

    u_bar      = clip(u, -max_torque, max_torque)
    theta_ddot = 3 g / (2 l) * sin(theta) - damping * theta_dot + 3 / (m l^2) * u_bar
    theta_dot' = clip(theta_dot + dt * theta_ddot, -max_speed, max_speed)
    theta'     = theta + dt * theta_dot'          # uses the *new* velocity

Two parameter sets (``docs/environments.md`` §2 and §3):

* :func:`thesis_params` — uniform rod, g = 9.80665, damping 0.01, no speed clip, cost
  ``(cos theta - 1)^2 + 1e-2 theta_dot^2 + 1e-2 u^2`` on the *unclipped* u, initial state
  ``N((pi, 0), diag(1e-2, 1e-6))``, horizon 200.
* :func:`gym_params` — gymnasium ``Pendulum-v1``: g = 10, no damping, speed clip 8, reward
  ``-(wrap(theta)^2 + 0.1 theta_dot^2 + 1e-3 u_bar^2)`` on the clipped u, initial state
  ``U([-pi, pi] x [-1, 1])``, horizon 200.

Kinks (where ``grad`` is not informative): the clip of u at ``|u| = max_torque`` and of the
speed at ``max_speed``; for the gym reward also the angle wrap at theta = pi (mod 2 pi).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jmbrl.envs.base import (
    FunctionalEnv,
    check_action_shape,
    check_params,
    check_state_action,
    check_state_shape,
    concrete_array,
    integer_problems,
)
from jmbrl.envs.registry import register
from jmbrl.envs.render import render_pendulum
from jmbrl.utils.fastmath import sincos

__all__ = [
    "PendulumEnv",
    "PendulumParams",
    "cost",
    "dynamics",
    "gym_params",
    "make_gym",
    "make_thesis",
    "observe",
    "reward",
    "sample_initial_state",
    "speed_bound",
    "swing_up_policy",
    "thesis_params",
]


@struct.dataclass
class PendulumParams:
    """Physical constants (pytree leaves, so they can be ``vmap``-ed over) and static options.

    Attributes:
        g, m, l, damping, dt, max_torque, max_speed: physics (SI units); ``max_speed = inf``
            disables the speed clip.
        cost_weights: ``(w_angle, w_speed, w_action)`` of the per-step cost.
        init_mean, init_cov: Gaussian initial state (``variant == "thesis"``).
        init_low, init_high: uniform initial state bounds (``variant == "gym"``).
        variant: ``"thesis"`` or ``"gym"``; selects the cost and the initial distribution.
        horizon: episode length in steps.

    Construction checks the constants (one ``ValueError`` naming every bad one): ``m``,
    ``l``, ``dt``, ``max_torque`` finite and > 0, ``max_speed`` > 0 (``inf``: no clip),
    ``g``, ``damping``, the cost weights and the diagonal of ``init_cov`` finite and >= 0,
    the initial-state tuples finite with ``init_low <= init_high``, ``horizon >= 1``. Only
    concrete Python and NumPy numbers are checked: JAX rebuilds params with tracers or
    batches as fields (``vmap``, ``jit``), which pass as they are.
    """

    g: float = 9.80665
    m: float = 1.0
    l: float = 1.0  # noqa: E741 (the physics symbol)
    damping: float = 1e-2
    dt: float = 0.05
    max_torque: float = 2.0
    max_speed: float = math.inf
    cost_weights: tuple[float, float, float] = (1.0, 1e-2, 1e-2)
    init_mean: tuple[float, float] = (math.pi, 0.0)
    init_cov: tuple[tuple[float, float], tuple[float, float]] = ((1e-2, 0.0), (0.0, 1e-6))
    init_low: tuple[float, float] = (-math.pi, -1.0)
    init_high: tuple[float, float] = (math.pi, 1.0)
    variant: str = struct.field(pytree_node=False, default="thesis")
    horizon: int = struct.field(pytree_node=False, default=200)

    def __post_init__(self):
        problems = check_params(self, _PARAM_RULES, "PendulumParams")
        low, high = concrete_array(self.init_low), concrete_array(self.init_high)
        if low is not None and high is not None and low.shape == high.shape:
            if not np.all(low <= high):
                problems.append(f"init_low={self.init_low} must be <= init_high={self.init_high}")
        cov = concrete_array(self.init_cov)
        if (
            cov is not None
            and cov.shape[:2] == (2, 2)
            and not np.all(np.diagonal(cov, 0, 0, 1) >= 0)
        ):
            problems.append(f"init_cov={self.init_cov} must have a diagonal >= 0 (variances)")
        if self.variant not in ("thesis", "gym"):
            problems.append(f"unknown pendulum variant {self.variant!r}; use 'thesis' or 'gym'")
        problems += integer_problems(self, ("horizon",))
        if problems:
            raise ValueError("PendulumParams: " + "; ".join(problems))


#: field -> (rule, shape) of PendulumParams' check (jmbrl.envs.base.check_params)
_PARAM_RULES = {
    "g": (">= 0", ()),
    "m": ("> 0", ()),
    "l": ("> 0", ()),
    "damping": (">= 0", ()),
    "dt": ("> 0", ()),
    "max_torque": ("> 0", ()),
    "max_speed": ("> 0 or inf", ()),
    "cost_weights": (">= 0", (3,)),
    "init_mean": ("finite", (2,)),
    "init_cov": ("finite", (2, 2)),
    "init_low": ("finite", (2,)),
    "init_high": ("finite", (2,)),
}


def thesis_params(**overrides) -> PendulumParams:
    """The thesis pendulum (smbrl ``src/environments/pendulum.py``)."""
    return PendulumParams(**overrides)


def gym_params(**overrides) -> PendulumParams:
    """Gymnasium's ``Pendulum-v1`` (its constants, reward and reset distribution)."""
    base = dict(
        g=10.0,
        damping=0.0,
        max_speed=8.0,
        cost_weights=(1.0, 0.1, 1e-3),
        variant="gym",
    )
    base.update(overrides)
    return PendulumParams(**base)


def _check_variant(params: PendulumParams) -> None:
    if params.variant not in ("thesis", "gym"):
        raise ValueError(f"unknown pendulum variant {params.variant!r}; use 'thesis' or 'gym'")


def _check_xu(who: str, x, u) -> None:
    """``x [2, ...]`` and ``u [1, ...]`` or a ``ValueError`` naming ``who`` (static)."""
    check_state_action(who, x, u, 2)


def _step_from_sin(params: PendulumParams, x: jax.Array, sin_theta, u: jax.Array) -> jax.Array:
    """Semi-implicit Euler step given ``sin(theta)`` of ``x`` (so callers can reuse it)."""
    theta, theta_dot = x[0], x[1]
    u_bar = jnp.clip(u[0], -params.max_torque, params.max_torque)
    theta_ddot = (
        3.0 * params.g / (2.0 * params.l) * sin_theta
        - params.damping * theta_dot
        + 3.0 / (params.m * params.l**2) * u_bar
    )
    theta_dot_next = jnp.clip(
        theta_dot + params.dt * theta_ddot, -params.max_speed, params.max_speed
    )
    theta_next = theta + params.dt * theta_dot_next
    return jnp.stack([theta_next, theta_dot_next])


def dynamics(params: PendulumParams, x: jax.Array, u: jax.Array) -> jax.Array:
    """One control step. ``x [2], u [1] -> x_next [2]``; u is clipped inside (also with
    trailing batch axes, ``x [2, B]``; a state or action of another length raises
    ``ValueError``).

    In float32 ``sin(theta)`` comes from :func:`jmbrl.utils.fastmath.sincos`, as in
    :func:`observe` (so the env's step, which reads it off the observation, and this function
    round alike): XLA's CPU ``sin`` was a large share of I2C's propagation of the dynamics at
    N = 1000 (BENCHMARKS.md, "I2C"). float64 uses ``jnp.sin``."""
    _check_xu("pendulum.dynamics", x, u)
    return _step_from_sin(params, x, sincos(x[0])[0], u)


def _thesis_cost(params: PendulumParams, cos_theta, theta_dot, u: jax.Array) -> jax.Array:
    w_angle, w_speed, w_action = params.cost_weights
    return w_angle * (cos_theta - 1.0) ** 2 + w_speed * theta_dot**2 + w_action * u[0] ** 2


def cost(params: PendulumParams, x: jax.Array, u: jax.Array) -> jax.Array:
    """Per-step cost on the pre-step state. ``x [2], u [1] -> []``; the env's reward is
    ``-cost`` (the Qube's ``cost`` is not its negative reward).

    thesis: ``w0 (cos theta - 1)^2 + w1 theta_dot^2 + w2 u^2`` with the raw u (0 upright,
    4 hanging at rest). gym: ``w0 wrap(theta)^2 + w1 theta_dot^2 + w2 clip(u)^2``.

    In float32 the thesis cost's ``cos`` is :func:`jmbrl.utils.fastmath.sincos`'s (under one
    ulp from the exact value): I2C evaluates the cost at 27 nodes per state and step, and
    XLA's CPU ``cos`` was about a third of the nudge's time at N = 1000 (BENCHMARKS.md).
    """
    _check_variant(params)
    _check_xu("pendulum.cost", x, u)
    if params.variant == "thesis":
        return _thesis_cost(params, sincos(x[0])[1], x[1], u)
    w_angle, w_speed, w_action = params.cost_weights
    theta, theta_dot = x[0], x[1]
    angle_term = (jnp.mod(theta + jnp.pi, 2.0 * jnp.pi) - jnp.pi) ** 2
    action = jnp.clip(u[0], -params.max_torque, params.max_torque)
    return w_angle * angle_term + w_speed * theta_dot**2 + w_action * action**2


def reward(params: PendulumParams, x: jax.Array, u: jax.Array) -> jax.Array:
    """``-cost``; for the gym variant exactly ``Pendulum-v1``'s reward."""
    return -cost(params, x, u)


def observe(params: PendulumParams, x: jax.Array) -> jax.Array:
    """``x [2] -> (cos theta, sin theta, theta_dot) [3]``.

    In float32 the sine and cosine come from :func:`jmbrl.utils.fastmath.sincos` (one fused
    range reduction, under one ulp from the exact values): the observation is the only trig
    of the env's step, and the fused one makes batched roll-outs markedly faster
    (BENCHMARKS.md).
    """
    del params
    check_state_shape(x, 2, "pendulum.observe")
    sin_theta, cos_theta = sincos(x[0])
    return jnp.stack([cos_theta, sin_theta, x[1]])


def sample_initial_state(params: PendulumParams, key: jax.Array) -> jax.Array:
    """Draw ``x0 [2]`` from the variant's initial-state distribution."""
    _check_variant(params)
    dtype = jnp.result_type(float)
    if params.variant == "thesis":
        mean = jnp.asarray(params.init_mean, dtype=dtype)
        cov = jnp.asarray(params.init_cov, dtype=dtype)
        return jax.random.multivariate_normal(key, mean, cov, method="svd", dtype=dtype)
    low = jnp.asarray(params.init_low, dtype=dtype)
    high = jnp.asarray(params.init_high, dtype=dtype)
    return jax.random.uniform(key, (2,), dtype=dtype, minval=low, maxval=high)


def swing_up_policy(
    params: PendulumParams,
    obs: jax.Array,
    energy_gain: float = 1.0,
    pd_zone: float = 0.35,
    pd_gain: tuple[float, float] = (10.0, 2.0),
) -> jax.Array:
    """Energy-pumping swing-up with PD balancing, on the observation ``(cos, sin, theta_dot)``.

    With ``E = 1/2 theta_dot^2 + k (cos theta - 1)`` (0 upright at rest, ``-2k`` hanging,
    ``k = 3g/(2l)``), ``dE/dt = theta_dot (3 u / (m l^2) - damping theta_dot)``, so
    ``u = sat(-energy_gain E theta_dot)`` pumps energy in until E = 0; within ``pd_zone`` rad of
    upright ``u = sat(-kp theta - kd theta_dot)``. A data-collection and demo controller
    (``obs [3] -> u [1]``), not an optimal one.
    """
    check_state_shape(obs, 3, "pendulum.swing_up_policy", "obs")
    cos_t, sin_t, theta_dot = obs[0], obs[1], obs[2]
    k = 1.5 * params.g / params.l
    energy = 0.5 * theta_dot**2 + k * (cos_t - 1.0)
    u_pump = -energy_gain * energy * theta_dot
    theta = jnp.arctan2(sin_t, cos_t)
    u_pd = -pd_gain[0] * theta - pd_gain[1] * theta_dot
    u = jnp.where(cos_t > jnp.cos(pd_zone), u_pd, u_pump)
    return jnp.clip(u, -params.max_torque, params.max_torque)[None]


def speed_bound(params: PendulumParams) -> float:
    """A finite bound on ``|theta_dot|``: the speed clip, or where damping beats the largest
    acceleration ``3g/(2l) + 3 u_max/(m l^2)`` (the velocity can never pass it); the float32
    maximum without either."""
    if np.isfinite(params.max_speed):
        return float(params.max_speed)
    max_acc = 1.5 * params.g / params.l + 3.0 * params.max_torque / (params.m * params.l**2)
    if params.damping > 0:
        return float(max_acc / params.damping)
    return float(np.finfo(np.float32).max)


class PendulumEnv(FunctionalEnv):
    """The pendulum as a :class:`brax.envs.base.Env` (``reward = -cost``, never done).

    Example::

        env = PendulumEnv()                       # thesis parameters
        state = env.reset(jax.random.key(0))
        state = env.step(state, jnp.array([0.5]))
    """

    #: the params that score episodes, not the physics (:mod:`jmbrl.utils.physics`): a
    #: checkpoint reloaded with other values of these is the same system
    SCORE_FIELDS = ("cost_weights", "horizon")

    def __init__(self, params: PendulumParams | None = None):
        self.params = thesis_params() if params is None else params
        _check_variant(self.params)

    def step(self, state, action):
        """One step; for the thesis variant the cos/sin of the pre-step angle are read from
        ``state.obs`` (``observe`` put them there) instead of being recomputed, which makes
        roll-outs faster on CPU (BENCHMARKS.md). The result is the same as the
        generic step of the pure functions (tested); the gym variant uses the generic step.
        """
        self.check_state(state)
        return self.step_unchecked(state, check_action_shape(action, self.action_size))

    def step_unchecked(self, state, action):
        """:meth:`step` without the action-shape check (also for ``[.., B]`` batch-last)."""
        if self.params.variant != "thesis":
            return super().step_unchecked(state, action)
        params = self.params
        x = state.pipeline_state
        u = jnp.asarray(action).astype(x.dtype)
        cos_theta, sin_theta = state.obs[0], state.obs[1]
        reward = -_thesis_cost(params, cos_theta, x[1], u)
        x_next = jax.lax.optimization_barrier(_step_from_sin(params, x, sin_theta, u))
        info = dict(state.info)
        info["u_applied"] = jnp.clip(u, -params.max_torque, params.max_torque)
        return state.replace(
            pipeline_state=x_next,
            obs=observe(params, x_next).astype(state.obs.dtype),
            reward=reward.astype(x.dtype),
            done=jnp.zeros_like(reward, dtype=x.dtype),
            info=info,
        )

    def dynamics_and_command(self, params, x, u):
        # The barrier stops XLA from fusing (and so recomputing sin(theta)) the step into both
        # the next state and the observation (faster roll-outs on CPU: BENCHMARKS.md).
        x_next = jax.lax.optimization_barrier(dynamics(params, x, u))
        return x_next, jnp.clip(u, -params.max_torque, params.max_torque)

    def reward(self, params, x, u):
        return reward(params, x, u)

    def observe(self, params, x):
        return observe(params, x)

    def sample_initial_state(self, params, key):
        return sample_initial_state(params, key)

    def angle_from_upright(self, params, x):
        del params
        return jnp.mod(x[0] + jnp.pi, 2 * jnp.pi) - jnp.pi

    @property
    def state_labels(self) -> tuple[str, ...]:
        return ("angle theta (rad)", "angular velocity (rad/s)")

    @property
    def action_label(self) -> str:
        return "torque u (N m)"

    @property
    def score_name(self) -> str:
        """``"cost"`` for the thesis pendulum (the thesis reports costs: lower is better),
        ``"return"`` for gymnasium's set (gymnasium's users read returns)."""
        return "cost" if self.params.variant == "thesis" else "return"

    @property
    def state_size(self) -> int:
        return 2

    @property
    def action_bound(self) -> float:
        return float(self.params.max_torque)

    @property
    def upright_state(self) -> np.ndarray:
        """``[n]`` upright and at rest."""
        return np.zeros(2, np.float32)

    @property
    def angle_dims(self) -> tuple[int, ...]:
        return (0,)

    @property
    def observation_size(self) -> int:
        return 3

    @property
    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(cos, sin, theta_dot)`` within ``+-(1, 1, speed_bound(params))``
        (gymnasium's ``Pendulum-v1``: ``+-(1, 1, 8)``)."""
        high = np.array([1.0, 1.0, speed_bound(self.params)], dtype=np.float32)
        return -high, high

    def render_frame(self, x) -> np.ndarray:
        """The rod at ``theta = x[0]`` (0 upright), ``uint8 [256, 256, 3]``."""
        return render_pendulum(float(x[0]))

    def spread_bounds(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """``theta ~ U[-pi, pi)``, ``theta_dot ~ U[-2, 2]`` rad/s."""
        return (-math.pi, -2.0), (math.pi, 2.0)

    def explore_states(self, key, num: int):
        """``theta ~ U[-pi, pi)``, ``theta_dot ~ U[-6, 6]`` rad/s (one key per dimension)."""
        k1, k2 = jax.random.split(key)
        theta = jax.random.uniform(k1, (num,), minval=-np.pi, maxval=np.pi)
        return jnp.stack([theta, jax.random.uniform(k2, (num,), minval=-6.0, maxval=6.0)], 1)

    def demo_policy(self, obs):
        """:func:`swing_up_policy` with its defaults."""
        return swing_up_policy(self.params, obs)

    def planning_problem(self):
        """The :class:`jmbrl.control.Problem` of this pendulum: :func:`dynamics` and
        :func:`cost` with its params, the torque bounds ``+-max_torque``."""
        from jmbrl.control import Problem

        p = self.params
        bound = float(p.max_torque)
        return Problem(
            functools.partial(dynamics, p),
            functools.partial(cost, p),
            state_dim=2,
            action_dim=1,
            action_low=-bound,
            action_high=bound,
        )

    @property
    def action_size(self) -> int:
        return 1

    @property
    def dt(self) -> float:
        return float(self.params.dt)


def make_thesis(**overrides) -> PendulumEnv:
    """``make("Pendulum-v0", **overrides)``: the thesis pendulum (:func:`thesis_params`)."""
    return PendulumEnv(thesis_params(**overrides))


def make_gym(**overrides) -> PendulumEnv:
    """``make("GymPendulum-v1", **overrides)``: gymnasium's set (:func:`gym_params`)."""
    return PendulumEnv(gym_params(**overrides))


register(
    "Pendulum-v0",
    make_thesis,
    description="thesis pendulum (g 9.80665, damping 0.01, cost (cos th - 1)^2 + ...)",
    brax_names=("jmbrl_pendulum",),
)
register(
    "GymPendulum-v1",
    make_gym,
    description="gymnasium Pendulum-v1 parameter set (g 10, speed clip 8, its reward)",
    brax_names=("jmbrl_gym_pendulum",),
)
