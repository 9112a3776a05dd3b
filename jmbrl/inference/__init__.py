"""Approximate Gaussian inference: moment propagation, cost nudges and covariance numerics.

* :mod:`jmbrl.inference.gaussian` — :class:`Gaussian` ``(mean, cov)`` and closed-form
  :func:`marginal`, :func:`conditional`, :func:`linear_conditional`, :func:`joint`,
  :func:`log_prob`, :func:`sample`.
* :mod:`jmbrl.inference.rules` — integration rules: :class:`Linearization`,
  :class:`Unscented` (:func:`cubature` = ``(1, 0, 0)``), :class:`GaussHermite`,
  :class:`MonteCarlo`.
* :mod:`jmbrl.inference.propagate` — :func:`propagate` ``(f, gaussian, rule)`` ->
  ``(output, cross_cov, ok)``, :func:`expectation`, :func:`sigma_points`.
* :mod:`jmbrl.inference.nudge` — the cost-likelihood update :func:`nudge` (importance weights
  on nodes, with the ESS), the exact :func:`nudge_quadratic`, :func:`expected_cost`.
* :mod:`jmbrl.inference.linalg` — :func:`symmetrize`, :func:`cholesky` (jitter ladder + flag),
  :func:`psd_solve`.

* :mod:`jmbrl.inference.batch_last` — the same operations (``cholesky``, ``psd_solve``,
  ``linear_conditional``, ``sigma_points``, ``propagate``, ``nudge``, ...) for a batch held
  with its axes *last* (``mean [n, *B]``, ``cov [n, n, *B]``): thousands of small Gaussians
  at once, as I2C's batched passes hold them (``from jmbrl.inference import batch_last``).
* :mod:`jmbrl.inference.parallel` — the linear-Gaussian Kalman filter and RTS smoother in
  parallel over time (``jax.lax.associative_scan``), with information-form likelihood sites.

The functions above are unbatched and free of ``jax.jit``: ``vmap`` over batches (or use
:mod:`~jmbrl.inference.batch_last`) and jit at the call site. A covariance that is not
positive definite raises ``ValueError`` eagerly and is flagged (``ok = False``) or NaN under
tracing; see :mod:`jmbrl.inference.linalg`.
"""

from jmbrl.inference.gaussian import (
    Gaussian,
    LinearGaussian,
    conditional,
    joint,
    linear_conditional,
    log_prob,
    marginal,
    sample,
    to_distrax,
)
from jmbrl.inference.linalg import (
    DEFAULT_JITTER,
    CholeskyResult,
    cholesky,
    psd_solve,
    symmetrize,
)
from jmbrl.inference.nudge import NudgeResult, expected_cost, nudge, nudge_quadratic
from jmbrl.inference.propagate import (
    Expectation,
    Propagated,
    SigmaPoints,
    expectation,
    propagate,
    sigma_points,
)
from jmbrl.inference.rules import (
    GaussHermite,
    Linearization,
    MonteCarlo,
    Rule,
    UnitNodes,
    Unscented,
    cubature,
    unit_nodes,
)

__all__ = [
    "DEFAULT_JITTER",
    "CholeskyResult",
    "Expectation",
    "GaussHermite",
    "Gaussian",
    "LinearGaussian",
    "Linearization",
    "MonteCarlo",
    "NudgeResult",
    "Propagated",
    "Rule",
    "SigmaPoints",
    "UnitNodes",
    "Unscented",
    "cholesky",
    "conditional",
    "cubature",
    "expectation",
    "expected_cost",
    "joint",
    "linear_conditional",
    "log_prob",
    "marginal",
    "nudge",
    "nudge_quadratic",
    "propagate",
    "psd_solve",
    "sample",
    "sigma_points",
    "symmetrize",
    "to_distrax",
    "unit_nodes",
]
