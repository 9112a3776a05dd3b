"""Initial-state sets the loop plans and is judged from: the env's own distribution and a
spread over the state space.

A global policy must work from anywhere it may start, not only from the states its plans
started from. Two sets cover that:

* :func:`jmbrl.loop.initial_states` — draws from the env's reset distribution (the pendulum
  hanging, the Qube near rest): how a real system starts;
* :func:`spread_states` — starts spread over the state space (below), the "from any start"
  test of thesis Fig. 5.15-5.16.

The spread is the env's own (``env.spread_bounds()``); for the systems here (``x`` as in
each env's docstring):

* pendulum ``(theta, theta_dot)``: ``theta ~ U[-pi, pi)``, ``theta_dot ~ U[-2, 2]`` rad/s;
* Qube ``(theta, alpha, theta_dot, alpha_dot)``: the arm ``theta ~ U[-0.5, 0.5]`` rad, the
  pendulum anywhere on the circle ``alpha ~ U[-pi, pi)``, the arm at rest and the pendulum
  ``alpha_dot ~ U[-2, 2]`` rad/s (well inside the box, so that every start can be caught).

Both are pure functions of a key (``split`` per dimension), so a fixed key gives the same
set on every machine.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["nearest_rows", "spread_bounds", "spread_states"]


def spread_bounds(env) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``(low [n], high [n])`` of :func:`spread_states` for ``env``: the env's own
    ``env.spread_bounds()``.

    Raises:
        ValueError: an env with no spread defined.
    """
    bounds = getattr(env, "spread_bounds", None)
    if bounds is None:
        raise ValueError(f"no spread of initial states is defined for {type(env).__name__}")
    return bounds()


def spread_states(env, key: jax.Array, num: int) -> jax.Array:
    """``[num, n]`` starts drawn uniformly from :func:`spread_bounds` (see the module)."""
    low, high = (jnp.asarray(b, jnp.float32) for b in spread_bounds(env))
    if int(num) < 1:
        raise ValueError(f"num must be >= 1, got {num}")
    return jax.random.uniform(key, (int(num), low.shape[0]), minval=low, maxval=high)


def nearest_rows(stored: jax.Array, x: jax.Array, angle_dims=()) -> jax.Array:
    """``[E]`` the row of ``stored [N, n]`` nearest to each ``x [E, n]`` (Euclidean, the
    differences of the ``angle_dims`` wrapped to ``[-pi, pi)``: a full turn is no distance),
    e.g. the controller planned from the nearest start."""
    diff = jnp.asarray(x)[:, None, :] - jnp.asarray(stored)[None, :, :]
    for d in angle_dims:
        diff = diff.at[..., d].set(jnp.mod(diff[..., d] + jnp.pi, 2 * jnp.pi) - jnp.pi)
    return jnp.argmin(jnp.sum(diff**2, axis=-1), axis=1)
