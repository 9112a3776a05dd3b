"""I2C in parallel over time: each iteration's filter and smoother as associative scans.

``I2CConfig(time_parallel=True)`` replaces the forward filter and the backward RTS smoother of
an I2C iteration (:mod:`jmbrl.control.i2c`, steps 1 and 2) by the linear-Gaussian filter and
smoother of :mod:`jmbrl.inference.parallel`, which run in ``O(log T)`` depth (Särkkä and
García-Fernández 2021; the iterated form of Yaghoobi, Corenflos, Hassan and Särkkä, "Parallel
iterated extended and sigma-point Kalman smoothers", ICASSP 2021). The controller update and
the evaluation pass (steps 3 and 4), the temperature and the stopping rule are unchanged.

**Linearisation.** Both non-linear pieces of the filter are replaced, for the whole horizon at
once, by linear-Gaussian ones fitted where the *previous* iteration's filter was
(``I2CState.linearisation``: its joints ``z_t = [s_t; u_t]`` before the nudge, ``p_t``, and
after it, ``f_t``; before the first iteration, the initial controller's evaluation pass for
both), with the same rules as the sequential filter:

* dynamics, by ``dynamics_rule`` (:func:`jmbrl.inference.batch_last.propagate` on ``f_t``,
  mean ``m_t``, covariance ``S_t``): statistical linear regression
  ``s_{t+1} ~ N(A_t z_t + b_t, Omega_t)`` with ``A_t = C_t^T S_t^-1``, ``b_t = mu_t - A_t m_t``,
  ``Omega_t = Sigma_t - A_t C_t`` plus ``dynamics_jitter`` (``mu_t, Sigma_t, C_t`` the
  propagated moments); for ``Linearization()`` this is the first order ``A_t = df/dz(m_t)``,
  ``Omega_t`` the model's predictive covariance (0 for deterministic dynamics) plus the jitter;
* the cost likelihood ``exp(-alpha c~(z))`` (``c~`` the cost plus the action-bound penalty),
  by the Gaussian *site* that turns ``p_t = N(m, S)`` into its nudge: the importance weights
  ``pi_i`` of ``cost_rule``'s nodes ``z_i = m + L xi_i`` (``S = L L^T``), exactly as
  :func:`jmbrl.inference.nudge`, give the nudged Gaussian ``N(m + L mu~, L R L^T)``
  (``mu~ = sum_i pi_i xi_i``, ``R = sum_i pi_i (xi_i - mu~)(xi_i - mu~)^T``), and the site is
  the ratio of the two in information form, computed in the whitened coordinates (no
  difference of two large inverses)::

      Lambda = L^-T (R^-1 - I)_+ L^-1,      eta = Lambda m + L^-T R^-1 mu~

  ``(.)_+`` projects onto the PSD cone (negative eigenvalues to 0, as iLQR's ``make_psd``):
  where the cost is concave (the hanging pendulum) the site has a negative-curvature
  direction, and applied to another prior than the one it was fitted on, it made the chain's
  joint precision indefinite (improper posteriors, NaN, in every pendulum run without it).
  For a quadratic cost with ``cost_rule=None`` the site is exact and independent of the
  point: ``Lambda = alpha W``, ``eta = alpha W z*``.

With the controller's exact conditional ``u_t | s_t ~ N(K_t s_t + k_t, U_t)`` the joint
``z_t`` is a linear-Gaussian chain, ``z_{t+1} = [A_t; K_{t+1} A_t] z_t + [b_t;
K_{t+1} b_t + k_{t+1}] + noise`` with covariance
``[[Omega, Omega K^T], [K Omega, K Omega K^T + U]]``, a site on each ``z_t`` and the prior
``z_0 = [s_0; K_0 s_0 + k_0]``; its smoothed marginals are the iteration's posterior, its
filtered and predicted ones the next iteration's linearisation points.

**Where it differs from the sequential pass.** The sequential filter propagates and nudges
each step's *current* belief, so its linearisation points move within the iteration; here
they are the previous iteration's for the whole horizon (as in the iterated smoothers).
Consequences:

* fitted at the sequential filter's own points (and without the projection) the chain *is*
  the sequential pass, to round-off, on the non-linear pendulum too
  (``tests/control/test_i2c_parallel.py``); so where the iterations settle (the points stop
  moving) and no site is concave, the two strategies share their fixed points;
* on a linear-quadratic problem (affine dynamics, which every rule propagates exactly, and
  the exact quadratic nudge) nothing depends on the points: every iteration, and so the
  result, equals the sequential one to round-off;
* on the thesis pendulum (10 initial states, Polyak, float32) it swings up to the same
  environment cost (135.5 against the sequential's 137.0 mean) but needs more iterations
  (61-100 against 38-43), and 8 of its 10 roll-outs leave ``|theta| < 0.25`` in the last
  20 steps (one inspected dropped in the last 10; the sequential's: none). Over six sets of
  ten initial states 1-7 of 10 hold the last 20 steps (the sequential 9-10), the mean costs
  within 6 % of each other: at the end of the horizon the controllers' feedback is far too
  weak to hold the pendulum up (``|K|`` about 0.13 where 4.9 is needed), so a roll-out stays
  up only as long as the plan's mean is balanced precisely, and the parallel's end point (a
  fixed point of the sequential pass too: warm-started there, it stays) is less precise.
  Caught by the LQR at upright as the loops act (``balance_lqr``), both hold 10/10 on all six
  sets, within 3 % of each other's cost (``BENCHMARKS.md``, "I2C in parallel over time");
  with a constant
  ``alpha = 5`` its iterations oscillate (mean cost 199 against 128): the lagged points make
  a large temperature's steps overshoot. Linearising along the previous *posterior* instead (the
  iterated smoothers' choice) stalled like iLQR from zero actions (mean cost about 400);
* on the Qube's true (deterministic) dynamics, the planning problem of ``mbrl-qube`` at
  T >= 200 with a constant ``alpha = 5``, it fails: the chain's smoothed means blow up from
  the first iteration (about 1e16 by t = 122), the gains follow and the result is NaN, flagged
  ``ok = False`` (float64 too; ``BENCHMARKS.md``); the sequential pass solves the same
  problem. It ran in the Qube-500 loop on the SNGP model;
* the scans' covariance updates are not square-root forms: in float32 a posterior
  covariance can come out a round-off below PSD, and is clipped to it (eigenvalues >= 0);
* the ESS in the metrics is that of the sites' fits on the previous points.

Work per iteration: the linearisation is one batched propagation and nudge over ``T`` (no
scan), and the two associative scans do about twice the sequential arithmetic on ``(n+m)``-
dimensional blocks in ``O(log T)`` steps: a win where many lanes wait (a GPU), not on a
two-core CPU (``benchmarks/bench_i2c_parallel.py``; the figures are in ``BENCHMARKS.md``).
The evaluation pass (step 4) is still a sequential scan over ``T`` in both strategies.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from jmbrl.control.controllers import TVLGC
from jmbrl.inference import Gaussian, LinearGaussian, unit_nodes
from jmbrl.inference import batch_last as bl
from jmbrl.inference.nudge import check_nudge_rule, log_weights
from jmbrl.inference.parallel import (
    LinearGaussianChain,
    Site,
    parallel_filter,
    parallel_smoother,
)

if TYPE_CHECKING:
    from jmbrl.control.i2c import I2CConfig, Problem

__all__ = ["cost_site", "linearised_dynamics", "parallel_posterior"]


def _matrix_first(q: Gaussian) -> Gaussian:
    """``mean [T, d, *B]``, ``cov [T, d, d, *B]`` -> ``[d, T, *B]``, ``[d, d, T, *B]``."""
    return Gaussian(jnp.moveaxis(q.mean, 0, 1), jnp.moveaxis(q.cov, 0, 2))


def linearised_dynamics(problem: Problem, config: I2CConfig, q: Gaussian):
    """Statistical linear regression of the dynamics on ``q`` (``mean [d, *B]``, ``cov
    [d, d, *B]``, ``d = n + m``) by ``config.dynamics_rule``.

    Returns:
        ``(LinearGaussian(gain [n, d, *B], offset [n, *B], cov [n, n, *B]), ok [*B])``: the
        ``s' ~ N(gain z + offset, cov)`` of the module docstring (``cov`` with the jitter).
    """
    from jmbrl.control.i2c import _dynamics_z

    def dynamics(z):
        return _dynamics_z(problem, z)

    n, ndim_batch = problem.state_dim, q.mean.ndim - 1
    pr = bl.propagate(dynamics, q, config.dynamics_rule, check_finite=False)
    gain = bl.transpose(bl.psd_solve(q.cov, pr.cross_cov))  # C^T S^-1
    offset = pr.output.mean - bl.matvec(gain, q.mean)
    eye = bl.eye(n, ndim_batch, q.mean.dtype)
    cov = (
        bl.symmetrize(pr.output.cov - bl.matmul(gain, pr.cross_cov)) + config.dynamics_jitter * eye
    )
    finite = jnp.all(jnp.isfinite(gain), axis=(0, 1)) & jnp.all(jnp.isfinite(cov), axis=(0, 1))
    return LinearGaussian(gain, offset, cov), pr.ok & finite


def _psd_part(a: jax.Array) -> jax.Array:
    """The nearest positive semi-definite matrix of each symmetric ``a [d, d, *B]`` (negative
    eigenvalues set to 0, as iLQR's ``make_psd``)."""
    d, batch = a.shape[0], a.shape[2:]
    flat = jnp.moveaxis(bl.symmetrize(a).reshape(d, d, -1), -1, 0)  # [B, d, d]
    w, V = jnp.linalg.eigh(flat)
    out = jnp.einsum("bij,bj,bkj->bik", V, jnp.maximum(w, 0.0), V)
    return bl.symmetrize(jnp.moveaxis(out, 0, -1).reshape(a.shape[:2] + batch))


def cost_site(problem: Problem, config: I2CConfig, q: Gaussian, alpha, low, high, psd=True):
    """The Gaussian site of the nudge ``N(q) exp(-alpha c~(z))`` on ``q`` (``mean [d, *B]``,
    ``cov [d, d, *B]``; ``alpha [*B]`` or ``[]``), as the module docstring; ``psd``: its
    precision projected onto the PSD cone.

    Returns:
        ``(precision [d, d, *B], shift [d, *B], ess [*B], ok [*B])``.
    """
    d, ndim_batch = q.mean.shape[0], q.mean.ndim - 1
    dtype = q.mean.dtype
    if config.cost_rule is None:
        W, target = (jnp.asarray(a, dtype) for a in problem.quadratic_cost)
        a = jnp.broadcast_to(jnp.asarray(alpha, dtype), q.mean.shape[1:])
        precision = W.reshape((d, d) + (1,) * ndim_batch) * a
        shift = (W @ target).reshape((d,) + (1,) * ndim_batch) * a
        ess = jnp.full(a.shape, jnp.inf, dtype)
        return precision, shift, ess, jnp.ones(a.shape, bool)
    from jmbrl.control.i2c import _cost_z

    n, rule = problem.state_dim, config.cost_rule
    check_nudge_rule(rule, d)

    def nudged_cost(z):  # the sequential filter's (jmbrl.control.i2c._nudge)
        u = z[n:]
        excess = u - jnp.clip(u, low, high)
        return _cost_z(problem, z) + config.action_penalty * jnp.sum(excess**2)

    chol = bl.cholesky(q.cov)
    sp = bl.sigma_points(q, rule, chol=chol)
    costs = bl.map_points(nudged_cost, sp.points)  # [p, *B]
    log_w = log_weights(sp.mean_weights).reshape(-1, *(1,) * ndim_batch)
    logits = log_w - jnp.asarray(alpha, dtype)[None] * costs
    log_z = jax.nn.logsumexp(logits, axis=0)
    log_pi = logits - log_z[None]
    pi = jnp.exp(log_pi)
    xi = np.asarray(unit_nodes(rule, d, dtype=dtype).xi, dtype).reshape((-1, d) + (1,) * ndim_batch)
    mu = jnp.sum(pi[:, None] * xi, axis=0)  # [d, *B], whitened nudged mean
    R = bl.weighted_cov(pi, xi - mu[None])  # whitened nudged covariance
    eye = bl.eye(d, ndim_batch, dtype)
    r_inv = bl.psd_solve(R, jnp.broadcast_to(eye, R.shape))
    L = chol.factor
    lam_w = r_inv - eye  # the site's precision in the whitened coordinates
    half = bl.solve_upper_t(L, _psd_part(lam_w) if psd else lam_w)  # L^-T (R^-1 - I)_+
    precision = bl.symmetrize(bl.solve_upper_t(L, bl.transpose(half)))
    shift = bl.matvec(precision, q.mean) + bl.solve_upper_t(L, bl.matvec(r_inv, mu))
    ess = jnp.exp(-jax.nn.logsumexp(2.0 * log_pi, axis=0))
    finite = jnp.all(jnp.isfinite(precision), axis=(0, 1)) & jnp.all(jnp.isfinite(shift), axis=0)
    return precision, shift, ess, sp.ok & jnp.isfinite(log_z) & finite


def _chain_posterior(dyn: LinearGaussian, precision, shift, ctrl: TVLGC, s0: Gaussian) -> Gaussian:
    """The smoothed joints ``[T]`` of one state's chain (unbatched, time first: ``dyn.gain
    [T-1, n, d]``, ``precision [T, d, d]``, ``ctrl.K [T, m, n]``, ``s0.mean [n]``)."""
    K, k, U = ctrl.K, ctrl.k, ctrl.cov
    m0, S0 = s0
    z0 = Gaussian(
        jnp.concatenate([m0, K[0] @ m0 + k[0]]),
        jnp.block([[S0, S0 @ K[0].T], [K[0] @ S0, K[0] @ S0 @ K[0].T + U[0]]]),
    )
    A, b, Om = dyn
    Kn, kn, Un = K[1:], k[1:], U[1:]  # the next step's controller
    KA = Kn @ A
    F = jnp.concatenate([A, KA], axis=1)
    c = jnp.concatenate([b, jnp.einsum("tmn,tn->tm", Kn, b) + kn], axis=1)
    OmK = Om @ jnp.swapaxes(Kn, 1, 2)
    Q = jnp.concatenate(
        [
            jnp.concatenate([Om, OmK], axis=2),
            jnp.concatenate([jnp.swapaxes(OmK, 1, 2), Kn @ OmK + Un], axis=2),
        ],
        axis=1,
    )
    site = Site(precision, shift, jnp.zeros(shift.shape[:1], shift.dtype))
    chain = LinearGaussianChain(z0, LinearGaussian(F, c, Q), site)
    filtered = parallel_filter(chain)
    return parallel_smoother(chain, filtered), filtered.predicted, filtered.filtered


def parallel_posterior(
    problem: Problem, config: I2CConfig, ctrl: TVLGC, s0: Gaussian, alpha, linearise_at: Gaussian,
    low, high, *, dynamics_at: Gaussian | None = None, psd_sites: bool = True,
):  # fmt: skip
    """The time-parallel filter and smoother of one I2C iteration, for a batch (batch last).

    Args:
        ctrl: the controller the filter runs, ``K [T, m, n, N]``, ``k [T, m, N]``,
            ``cov [T, m, m, N]``.
        s0: the initial states, ``mean [n, N]``, ``cov [n, n, N]``.
        alpha: ``[N]`` the temperatures.
        linearise_at: the joints the cost sites (and, without ``dynamics_at``, the dynamics)
            are fitted on (I2C: the previous filter's priors), ``mean [T, n+m, N]``,
            ``cov [T, n+m, n+m, N]``.
        low, high: ``[m]`` the action bounds.
        dynamics_at: other joints (same shapes) for the dynamics alone (I2C: the previous
            filter's nudged joints): with the sequential filter's here and its priors as
            ``linearise_at`` (and ``psd_sites=False``) the result is the sequential pass's,
            which the tests check.
        psd_sites: project each site's precision onto the PSD cone (see the module
            docstring).

    Returns:
        ``(posterior, ess [T, N], ok [T, N], (prior, nudged))``: the smoothed joints
        ``mean [T, n+m, N]``, ``cov [T, n+m, n+m, N]``, the nudge sites' ESS, the flags, and
        the chain's predicted and filtered joints (the same shapes; the next iteration's
        linearisation points).
    """
    q = _matrix_first(linearise_at)  # [d, T, N], [d, d, T, N]
    q_dyn = q if dynamics_at is None else _matrix_first(dynamics_at)
    q_dyn = jax.tree.map(lambda a: a[..., :-1, :], q_dyn)  # s_T is not needed
    dyn, ok_dyn = linearised_dynamics(problem, config, q_dyn)
    precision, shift, ess, ok_site = cost_site(problem, config, q, alpha, low, high, psd=psd_sites)

    def time_first(a):  # [..., T, N] -> [T, ..., N]
        return jnp.moveaxis(a, -2, 0)

    per_state = jax.vmap(_chain_posterior, in_axes=-1, out_axes=-1)
    post, prior, nudged = per_state(
        jax.tree.map(time_first, dyn), time_first(precision), time_first(shift),
        TVLGC(ctrl.K, ctrl.k, ctrl.cov), s0,
    )  # fmt: skip
    # the scans' covariance updates are not square-root forms: in float32 a covariance whose
    # smallest eigenvalue is the 1e-6 of the initial state can come out of them a round-off
    # below zero, which the controller update's factorisation would flag; clip it to 0
    cov = jnp.moveaxis(_psd_part(jnp.moveaxis(post.cov, 0, 2)), 2, 0)
    post = Gaussian(post.mean, cov)
    finite = jnp.all(jnp.isfinite(post.mean), axis=1) & jnp.all(jnp.isfinite(post.cov), axis=(1, 2))
    ok_dyn = jnp.concatenate([ok_dyn, jnp.ones_like(ok_dyn[-1:])])
    return post, ess, ok_site & ok_dyn & finite, (prior, nudged)
