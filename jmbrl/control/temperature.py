"""Temperature (inverse-temperature ``alpha``) strategies of I2C, one value per initial state.

The cost likelihood ``exp(-alpha c(z))`` nudges the state-action belief towards low cost; how
far is set by ``alpha``. After each smoothing pass I2C evaluates the new closed-loop
controller without the nudge (``alpha = 0``) and hands a strategy the
:class:`TemperatureStats` of that *policy trajectory*: the costs ``c_tp`` at the nodes ``z_tp``
(weights ``w_p``) of each step's state-action Gaussian, and the cumulative costs.

Strategies are frozen dataclasses (static under ``jit``) with two pure methods, written for
one initial state and ``vmap``-ed over the batch by the solver:

* ``initial(stats) -> alpha`` from the initial controller's policy trajectory (so the first
  iteration already nudges; the original started at ``alpha = 0`` and wasted it);
* ``update(alpha, stats) -> alpha``.

Strategies (``E_t = sum_p w_p c_tp``, the expected cost of step ``t``):

* :class:`Constant`: ``alpha`` fixed.
* :class:`Polyak`: the thesis's "Polyak step size" (original ``PolyakStepSize``),
  ``alpha = sum_t E_t / sum_t max_p c_tp`` (in ``(0, 1]``; a heuristic, not the textbook
  Polyak step).
* :class:`MaximumLikelihood` (EM): ``alpha = T / sum_t E_t``, the maximiser of the
  exponential likelihood ``prod_t alpha exp(-alpha E_t)``.
* :class:`KLConstrained`: the largest ``alpha`` whose importance weights
  ``pi_tp ∝ w_p exp(-alpha c_tp)`` keep the mean per-step ``KL(pi_t || w)`` at most
  ``epsilon`` (a relative-entropy trust region as in REPS). The KL grows monotonically with
  ``alpha``, so the 1-D dual is solved by bisection on ``log alpha`` (fixed iterations: jittable).
* :class:`QuadraticModel`: the original's rule
  ``alpha' = alpha (C_prev - C_post) / (2 (C_prev - C_policy))`` from a quadratic model of the
  cost along the step, with the factor clipped to ``[1/10, 10]`` (the original divided by
  ``+1e-6`` only, which explodes when the costs stall).
* :class:`Annealing`: ``alpha_i = start + (end - start) min(i / N, 1)^2``.

All results are clipped to ``[min_alpha, max_alpha]`` of the strategy. Construction checks
the settings (one ``ValueError`` naming every bad one): ``0 < min_alpha <= max_alpha``,
finite; ``Constant.value`` finite and > 0 (a temperature of 0 or below never moves the
belief: I2C would report the zero policy as converged); ``KLConstrained.epsilon`` finite and
>= 0 with ``iterations >= 1``; ``Annealing`` ``start >= 0``, ``end > 0``, ``steps >= 1``.
"""

from __future__ import annotations

import dataclasses
import math
from numbers import Integral, Real
from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = [
    "Annealing",
    "Constant",
    "KLConstrained",
    "MaximumLikelihood",
    "Polyak",
    "QuadraticModel",
    "TemperatureStats",
    "temperature_from_name",
]


class TemperatureStats(NamedTuple):
    """What a strategy sees, for one initial state.

    Attributes:
        node_costs: ``[T, P]`` costs at the nodes of each step's state-action Gaussian of the
            policy trajectory (closed loop, no nudge).
        node_weights: ``[P]`` the nodes' mean weights (sum to 1).
        policy_cost: ``[]`` cumulative cost of the policy trajectory's means.
        posterior_cost: ``[]`` cumulative cost of the smoothed posterior means.
        prev_policy_cost: ``[]`` the policy cost of the previous iteration.
        iteration: ``[]`` int, the iteration that produced these statistics (0-based).
    """

    node_costs: jax.Array
    node_weights: jax.Array
    policy_cost: jax.Array
    posterior_cost: jax.Array
    prev_policy_cost: jax.Array
    iteration: jax.Array


def _expected(stats: TemperatureStats) -> jax.Array:
    return stats.node_costs @ stats.node_weights  # [T]


def _bad_number(name: str, value, low: float, inclusive: bool) -> str | None:
    """The problem of a setting that must be a finite real number ``> low`` (``>=`` with
    ``inclusive``), or ``None``."""
    bound = f"{'>=' if inclusive else '>'} {low:g}"
    if isinstance(value, jax.core.Tracer):  # traced (a strategy built inside jit): unchecked
        return None
    if isinstance(value, bool) or not isinstance(value, Real | jax.Array):
        return f"{name}={value!r} must be a finite number {bound}"
    try:
        number = float(value)
    except TypeError:  # a traced or non-scalar array
        return f"{name}={value!r} must be a finite number {bound} (a Python number)"
    if not (math.isfinite(number) and (number >= low if inclusive else number > low)):
        return f"{name}={value!r} must be a finite number {bound}"
    return None


def _bad_count(name: str, value) -> str | None:
    if isinstance(value, bool) or not isinstance(value, Integral) or value < 1:
        return f"{name}={value!r} must be an integer >= 1"
    return None


@dataclasses.dataclass(frozen=True)
class _Bounded:
    # keyword-only: as plain fields they came first, so Constant(5.0) set min_alpha, not value
    min_alpha: float = dataclasses.field(default=1e-6, kw_only=True)
    max_alpha: float = dataclasses.field(default=1e6, kw_only=True)

    def __post_init__(self):
        problems = [
            p
            for p in (
                _bad_number("min_alpha", self.min_alpha, 0.0, inclusive=False),
                _bad_number("max_alpha", self.max_alpha, 0.0, inclusive=False),
            )
            if p
        ]
        if not problems and not self.min_alpha <= self.max_alpha:
            problems.append(f"min_alpha={self.min_alpha!r} must be <= max_alpha={self.max_alpha!r}")
        problems += [p for p in self._problems() if p]
        if problems:
            raise ValueError(f"{type(self).__name__}: " + "; ".join(problems))

    def _problems(self) -> list[str | None]:
        """The subclass's own settings' problems (``None`` for a good one)."""
        return []

    def _clip(self, alpha):
        return jnp.clip(alpha, self.min_alpha, self.max_alpha)

    def initial(self, stats: TemperatureStats) -> jax.Array:
        return self.update(jnp.ones_like(stats.policy_cost), stats)

    def update(self, alpha, stats: TemperatureStats) -> jax.Array:  # pragma: no cover
        raise NotImplementedError


@dataclasses.dataclass(frozen=True)
class Constant(_Bounded):
    """A fixed ``alpha``."""

    value: float = 1.0

    def _problems(self):
        return [_bad_number("value", self.value, 0.0, inclusive=False)]

    def update(self, alpha, stats):
        return self._clip(jnp.full_like(stats.policy_cost, self.value))


@dataclasses.dataclass(frozen=True)
class Polyak(_Bounded):
    """``alpha = sum_t E_t / sum_t max_p c_tp`` (the thesis's default)."""

    def update(self, alpha, stats):
        num = jnp.sum(_expected(stats))
        den = jnp.sum(jnp.max(stats.node_costs, axis=-1))
        return self._clip(num / jnp.maximum(den, jnp.finfo(den.dtype).tiny))


@dataclasses.dataclass(frozen=True)
class MaximumLikelihood(_Bounded):
    """EM: ``alpha = T / sum_t E_t``."""

    def update(self, alpha, stats):
        total = jnp.sum(_expected(stats))
        horizon = stats.node_costs.shape[0]
        return self._clip(horizon / jnp.maximum(total, jnp.finfo(total.dtype).tiny))


def _mean_kl(log_alpha, costs, weights):
    """Mean over t of ``KL(pi_t || w)`` for ``pi_tp ∝ w_p exp(-alpha c_tp)``."""
    alpha = jnp.exp(log_alpha)
    log_w = jnp.log(jnp.where(weights > 0, weights, 1.0))
    shifted = costs - jnp.min(costs, axis=-1, keepdims=True)  # exact: softmax is shift-free
    logits = jnp.where(weights > 0, log_w - alpha * shifted, -jnp.inf)
    log_pi = logits - jax.nn.logsumexp(logits, axis=-1, keepdims=True)
    pi = jnp.exp(log_pi)
    kl = jnp.sum(jnp.where(weights > 0, pi * (log_pi - log_w), 0.0), axis=-1)
    return jnp.mean(kl)


@dataclasses.dataclass(frozen=True)
class KLConstrained(_Bounded):
    """The largest ``alpha`` with mean per-step ``KL(pi_t || w) <= epsilon`` (bisection)."""

    epsilon: float = 0.1
    iterations: int = 60

    def _problems(self):
        return [
            _bad_number("epsilon", self.epsilon, 0.0, inclusive=True),
            _bad_count("iterations", self.iterations),
        ]

    def update(self, alpha, stats):
        costs, weights = stats.node_costs, stats.node_weights
        lo = jnp.log(jnp.asarray(self.min_alpha, costs.dtype))
        hi = jnp.log(jnp.asarray(self.max_alpha, costs.dtype))

        def body(_, bounds):
            lo, hi = bounds
            mid = 0.5 * (lo + hi)
            too_far = _mean_kl(mid, costs, weights) > self.epsilon
            return jnp.where(too_far, lo, mid), jnp.where(too_far, mid, hi)

        lo, _ = jax.lax.fori_loop(0, self.iterations, body, (lo, hi))
        return self._clip(jnp.exp(lo))


@dataclasses.dataclass(frozen=True)
class QuadraticModel(_Bounded):
    """``alpha' = alpha (C_prev - C_post) / (2 (C_prev - C_policy))``, factor in [0.1, 10]."""

    def initial(self, stats):
        return MaximumLikelihood(min_alpha=self.min_alpha, max_alpha=self.max_alpha).update(
            None, stats
        )

    def update(self, alpha, stats):
        num = stats.prev_policy_cost - stats.posterior_cost
        den = 2.0 * (stats.prev_policy_cost - stats.policy_cost)
        safe = jnp.abs(den) > 1e-12
        factor = jnp.where(safe, num / jnp.where(safe, den, 1.0), 1.0)
        return self._clip(alpha * jnp.clip(factor, 0.1, 10.0))


@dataclasses.dataclass(frozen=True)
class Annealing(_Bounded):
    """``alpha_i = start + (end - start) min(i / steps, 1)^2``."""

    start: float = 1e-2
    end: float = 5.0
    steps: int = 35

    def _problems(self):
        return [
            _bad_number("start", self.start, 0.0, inclusive=True),
            _bad_number("end", self.end, 0.0, inclusive=False),
            _bad_count("steps", self.steps),
        ]

    def initial(self, stats):
        return self._clip(jnp.full_like(stats.policy_cost, self.start))

    def update(self, alpha, stats):
        frac = jnp.minimum((stats.iteration + 1) / self.steps, 1.0)
        value = self.start + (self.end - self.start) * frac**2
        return self._clip(jnp.full_like(stats.policy_cost, value))


_STRATEGIES = {
    "constant": Constant,
    "polyak": Polyak,
    "ml": MaximumLikelihood,
    "kl": KLConstrained,
    "quadratic": QuadraticModel,
    "annealing": Annealing,
}


def temperature_from_name(name: str, **kwargs):
    """Build a strategy by name: ``constant``, ``polyak``, ``ml``, ``kl``, ``quadratic``,
    ``annealing`` (keyword arguments go to its constructor)."""
    if name not in _STRATEGIES:
        raise ValueError(
            f"unknown temperature strategy {name!r}; choose one of {', '.join(_STRATEGIES)}"
        )
    return _STRATEGIES[name](**kwargs)
