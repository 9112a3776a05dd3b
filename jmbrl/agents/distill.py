"""Moment-matching distillation of I2C controllers into an SNGP policy (thesis §5.1.6.1).

**Data.** For every local controller ``i`` and time step ``t`` of an
:class:`~jmbrl.control.I2CResult`, the smoothed posterior gives the state marginal
``N(mu^i_t, S^i_t)`` and the controller the conditional action Gaussian
``N(K^i_t s + k^i_t, U^i_t)`` (its mean saturated at the controller's bounds, if any, as
:meth:`TVLGC.mean <jmbrl.control.TVLGC.mean>`). Every ``(i, t)`` contributes the row at the
mean ``s = mu^i_t`` and, with ``sigma_points=True``, the ``2n`` spherical cubature points
``s = mu^i_t +- sqrt(n) L e_j`` (``S = L L^T``) of the state marginal, each with the
controller's conditional action at that state: ``2n + 1`` rows per step, five for the
pendulum (the thesis's "quintupling"). The thesis speaks of "the sigma points of the Gaussian
action distributions"; the action Gaussian is conditional on the state, so its sigma points
are read here (as in the original, L1173-1206) as the sigma points of the state marginal,
labelled with the conditional action there.

**Split.** ``split_by="controller"`` holds out whole controllers (every row of a held-out
controller, sigma points included, is in the evaluation set only); ``"random"`` holds out
random rows (its evaluation loss is then an interpolation loss: the sigma points of one
step are close to each other). The original put every row in both sets (its §7 item 2).

**Training.** The loss is the thesis's M-projection (eq. 3.23): the mean over the batch of
``KL[N(target) || predictive]`` (:func:`jmbrl.models.blr.moment_matching_loss`, through
``SNGP.mm_loss``), trained by :func:`jmbrl.models.train.train_loop`, the loop of
:func:`jmbrl.models.train.fit` (one jitted epoch: a shuffle and a ``lax.scan`` over the
minibatches with the optax Adam step); training stops when both the training and evaluation
loss are below ``stop_loss`` (thesis: ``1e-3``) or after ``max_epochs``.

**Policy.** :func:`distilled_policy` is the fitted model as an
:class:`~jmbrl.agents.sngp_policy.PolicyModel`, the SNGP policy that DAgger trains and the
checkpoints record, with identity whitenings (the fit is on the unwhitened inputs and actions).

Usage::

    data = distillation_data(i2c_result, encode=lambda s: encode_angles(s, (0,)))
    model = SNGP(out_dim=m, hidden=(128, 128), num_features=256)
    fitted = fit_moment_matching(model, data, DistillConfig(), jax.random.key(0))
    pm = distilled_policy(model, fitted.variables, n, angle_dims=(0,), low=-2.0, high=2.0)
    u = as_policy(pm)(key, x, t)       # x [n] -> u [m]; jmbrl.agents.sngp_policy.as_policy
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jmbrl.agents.sngp_policy import PolicyModel, PolicyParams
from jmbrl.inference.gaussian import Gaussian
from jmbrl.inference.propagate import sigma_points as place_sigma_points
from jmbrl.inference.rules import cubature
from jmbrl.models.train import check_target_width, check_training_settings, train_loop
from jmbrl.models.transforms import identity_whitening

__all__ = [
    "DistillConfig",
    "DistillData",
    "DistillResult",
    "RowSplit",
    "distillation_data",
    "distilled_policy",
    "fit_moment_matching",
    "mm_loss",
    "split_rows",
    "validate_distillation_data",
]

_SPLITS = ("controller", "random")


class DistillData(NamedTuple):
    """The distillation data set (numpy arrays).

    Attributes:
        inputs: ``[P, d]`` model inputs (``encode`` of the states).
        target_mean: ``[P, m]`` the controllers' conditional mean actions at the states.
        target_cov: ``[P, m, m]`` the controllers' action covariances.
        groups: ``[P]`` int, the controller index of each row.
    """

    inputs: np.ndarray
    target_mean: np.ndarray
    target_cov: np.ndarray
    groups: np.ndarray


@dataclasses.dataclass(frozen=True)
class DistillConfig:
    """Settings of :func:`fit_moment_matching` (thesis defaults where it gives them; frozen,
    hashable, checked on construction).

    Attributes:
        learning_rate: Adam step size (thesis: ``1e-4``).
        batch_size: minibatch size (capped at the training set size; the remainder of an
            epoch's shuffle is dropped).
        max_epochs: epoch limit.
        eval_fraction: share of the controllers (``split_by="controller"``) or rows
            (``"random"``) held out; 0 disables the evaluation set (the stopping rule then
            uses the training loss alone).
        split_by: ``"controller"`` or ``"random"``.
        stop_loss: stop once the training and evaluation loss are both below it (thesis
            ``1e-3``; ``-inf`` never stops).
        log_every: epochs between progress lines (0: silent).
        grad_clip: global-norm gradient clip (0 disables).
    """

    learning_rate: float = 1e-4
    batch_size: int = 256
    max_epochs: int = 1000
    eval_fraction: float = 0.2
    split_by: str = "controller"
    stop_loss: float = 1e-3
    log_every: int = 100
    grad_clip: float = 10.0

    def __post_init__(self):
        """Raise ``ValueError`` naming every bad setting
        (:func:`~jmbrl.models.train.check_training_settings`)."""
        check_training_settings(self, {"split_by": _SPLITS})


class DistillResult(NamedTuple):
    """``variables`` of the trained model, per-epoch ``train_loss`` / ``eval_loss`` (numpy
    ``[epochs]``; ``eval_loss`` repeats the training loss when there is no evaluation set),
    ``epochs`` run, wall time ``train_s`` and the row indices ``train_index`` /
    ``eval_index`` of the split."""

    variables: Any
    train_loss: np.ndarray
    eval_loss: np.ndarray
    epochs: int
    train_s: float
    train_index: np.ndarray
    eval_index: np.ndarray


def _state_rows(mean: jax.Array, cov: jax.Array, with_points: bool):
    """States ``[p, n]`` of one marginal: the mean, then its cubature points; and ``ok``."""
    if not with_points:
        return mean[None], jnp.asarray(True)
    sp = place_sigma_points(Gaussian(mean, cov), cubature())
    return jnp.concatenate([mean[None], sp.points]), sp.ok


def distillation_data(
    result,
    encode: Callable[[jax.Array], jax.Array] | None = None,
    sigma_points: bool = True,
) -> DistillData:
    """The moment-matching data of the controllers of an I2C result (module docstring).

    Args:
        result: an :class:`~jmbrl.control.I2CResult` (or anything with ``.controller``, a
            :class:`~jmbrl.control.TVLGC` with a leading ``N`` axis, and ``.posterior``, a
            Gaussian with ``mean [N, T, n+m]`` and ``cov [N, T, n+m, n+m]``).
        encode: maps states ``[P, n]`` to model inputs ``[P, d]`` (e.g. sin/cos of angles);
            identity by default.
        sigma_points: add the ``2n`` cubature points of each state marginal.

    Returns:
        :class:`DistillData` with ``P = N T (2n + 1)`` rows (``N T`` without sigma points),
        ordered by controller, then time, then point (the mean first, then the cubature
        points ``+sqrt(n) L e_j``, ``j = 1..n``, then ``-sqrt(n) L e_j``).

    Raises:
        ValueError: mismatched shapes, non-finite values, a state covariance that is not
            positive definite (with ``sigma_points``) or an action covariance that is not.
    """
    ctrl, post = result.controller, result.posterior
    K, k, U = (np.asarray(a) for a in (ctrl.K, ctrl.k, ctrl.cov))
    pm, pc = np.asarray(post.mean), np.asarray(post.cov)
    if K.ndim != 4:
        raise ValueError(
            f"distillation_data: controller.K must be [N, T, m, n] (a batch of controllers), "
            f"got shape {K.shape}"
        )
    N, T, m, n = K.shape
    expect = {
        "controller.k": (k.shape, (N, T, m)),
        "controller.cov": (U.shape, (N, T, m, m)),
        "posterior.mean": (pm.shape, (N, T, n + m)),
        "posterior.cov": (pc.shape, (N, T, n + m, n + m)),
    }
    for name, (got, want) in expect.items():
        if tuple(got) != want:
            raise ValueError(
                f"distillation_data: {name} has shape {tuple(got)}, expected {want} "
                f"(from controller.K [N={N}, T={T}, m={m}, n={n}])"
            )
    bounds = {}
    for name in ("low", "high"):
        b = getattr(ctrl, name, None)
        if b is not None:
            b = np.broadcast_to(np.asarray(b), (N, T, m))
            bounds[name] = b
    for name, a in [("controller.K", K), ("controller.k", k), ("controller.cov", U)] + [
        ("posterior.mean", pm),
        ("posterior.cov", pc),
    ]:
        if not np.all(np.isfinite(a)):
            raise ValueError(f"distillation_data: {name} has non-finite (NaN/inf) entries")

    mu, S = jnp.asarray(pm[..., :n]), jnp.asarray(pc[..., :n, :n])
    states, ok = jax.vmap(jax.vmap(lambda a, b: _state_rows(a, b, sigma_points)))(mu, S)
    if not bool(jnp.all(ok)):
        bad = np.argwhere(~np.asarray(ok))[0]
        raise ValueError(
            "distillation_data: the state covariance posterior.cov[i, t, :n, :n] is not "
            f"positive definite at (i, t) = {tuple(int(v) for v in bad)} (needed for its sigma "
            "points; pass sigma_points=False to use the means only)"
        )
    states = np.asarray(states)  # [N, T, p, n]
    p = states.shape[2]
    mean = np.einsum("itmn,itpn->itpm", K, states) + k[:, :, None]
    if "low" in bounds:
        mean = np.maximum(mean, bounds["low"][:, :, None])
    if "high" in bounds:
        mean = np.minimum(mean, bounds["high"][:, :, None])
    cov = np.broadcast_to(U[:, :, None], (N, T, p, m, m))
    flat_states = states.reshape(-1, n)
    inputs = flat_states if encode is None else np.asarray(encode(jnp.asarray(flat_states)))
    if inputs.ndim != 2 or inputs.shape[0] != flat_states.shape[0]:
        raise ValueError(
            f"distillation_data: encode must map states [P, n] to [P, d], got {inputs.shape} "
            f"from {flat_states.shape}"
        )
    groups = np.broadcast_to(np.arange(N)[:, None, None], (N, T, p)).reshape(-1)
    data = DistillData(
        inputs, mean.reshape(-1, m), np.ascontiguousarray(cov).reshape(-1, m, m), groups.copy()
    )
    return validate_distillation_data(*data)


def validate_distillation_data(inputs, target_mean, target_cov, groups) -> DistillData:
    """Check shapes, finiteness and positive definite target covariances.

    Raises:
        ValueError: with the offending array and shape in the message.
    """
    x, mean, cov, groups = (np.asarray(a) for a in (inputs, target_mean, target_cov, groups))
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"inputs must be [P > 0, d], got shape {x.shape}")
    P = x.shape[0]
    if mean.ndim != 2 or mean.shape[0] != P:
        raise ValueError(f"target_mean must be [P={P}, m], got shape {mean.shape}")
    m = mean.shape[1]
    if cov.shape != (P, m, m):
        raise ValueError(f"target_cov must be [P={P}, m={m}, m={m}], got shape {cov.shape}")
    if groups.shape != (P,):
        raise ValueError(f"groups must be [P={P}], got shape {groups.shape}")
    for name, a in [("inputs", x), ("target_mean", mean), ("target_cov", cov)]:
        if not np.all(np.isfinite(a)):
            rows = np.unique(np.argwhere(~np.isfinite(a))[:, 0])
            raise ValueError(f"{name} has non-finite (NaN/inf) entries in rows {rows[:5]}...")
    sym = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    min_eig = np.linalg.eigvalsh(sym.astype(np.float64)).min(axis=-1)
    if np.any(min_eig <= 0):
        row = int(np.argmin(min_eig))
        raise ValueError(
            f"target_cov is not positive definite (row {row}, smallest eigenvalue "
            f"{min_eig[row]:.3g}); the KL needs a proper target Gaussian: floor the "
            "controllers' action covariance"
        )
    return DistillData(x, mean, cov, groups.astype(np.int64))


class RowSplit(NamedTuple):
    """A held-out split of the rows (:func:`split_rows`); unpacks as
    ``train_index, eval_index``.

    Attributes:
        train_index: ``[P_train]`` int, the sorted training rows.
        eval_index: ``[P_eval]`` int, the sorted evaluation rows (``[0]`` without an
            evaluation set).
    """

    train_index: np.ndarray
    eval_index: np.ndarray


def split_rows(
    groups, eval_fraction: float, split_by: str = "controller", key: jax.Array | None = None
) -> RowSplit:
    """:class:`RowSplit` ``(train_index, eval_index)`` (sorted row indices) of a held-out
    split.

    ``"controller"``: ``round(eval_fraction * G)`` of the ``G`` distinct groups (at least one,
    at most ``G - 1``) are held out entirely; ``"random"``: ``round(eval_fraction * P)`` rows.
    ``eval_fraction = 0``: no evaluation rows.

    Raises:
        ValueError: an unknown ``split_by``, a fraction outside ``[0, 1)``, or a controller
            split with a single controller.
    """
    if split_by not in _SPLITS:
        raise ValueError(f"split_by must be one of {_SPLITS}, got {split_by!r}")
    if not 0.0 <= eval_fraction < 1.0:
        raise ValueError(f"eval_fraction must be in [0, 1), got {eval_fraction}")
    groups = np.asarray(groups)
    P = groups.shape[0]
    key = jax.random.key(0) if key is None else key
    if eval_fraction == 0.0:
        return RowSplit(np.arange(P), np.arange(0))
    if split_by == "random":
        n_eval = min(max(int(round(eval_fraction * P)), 1), P - 1)
        if n_eval < 1:
            raise ValueError(f"a random split needs at least 2 rows, got {P}")
        held = np.zeros(P, bool)
        held[np.asarray(jax.random.permutation(key, P))[:n_eval]] = True
    else:
        ids = np.unique(groups)
        G = ids.shape[0]
        if G < 2:
            raise ValueError(
                "split_by='controller' needs at least 2 controllers to hold one out, got "
                f"{G}; use split_by='random' or eval_fraction=0"
            )
        n_eval = min(max(int(round(eval_fraction * G)), 1), G - 1)
        held_ids = ids[np.asarray(jax.random.permutation(key, G))[:n_eval]]
        held = np.isin(groups, held_ids)
    return RowSplit(np.flatnonzero(~held), np.flatnonzero(held))


def mm_loss(model, variables, x, target_mean, target_cov, train: bool = False, mutable=()):
    """The moment-matching loss ``mean KL[N(target) || model's predictive]`` of a batch
    ``x [b, d]``, ``target_mean [b, m]``, ``target_cov [b, m, m]``, through ``model.mm_loss``
    (thesis eq. 3.23). With ``mutable`` (e.g. ``["spectral_stats"]`` in train mode) returns
    ``(loss, updates)`` like ``model.apply``; ``functools.partial(mm_loss, model)`` is a loss
    function of :mod:`jmbrl.models.train`."""
    if mutable:
        return model.apply(
            variables, x, target_mean, target_cov, train, method="mm_loss", mutable=list(mutable)
        )
    return model.apply(variables, x, target_mean, target_cov, train, method="mm_loss")


def fit_moment_matching(
    model,
    data: DistillData,
    config: DistillConfig | None = None,
    key: jax.Array | None = None,
    variables: Any = None,
    log: Callable[[str], None] | None = print,
) -> DistillResult:
    """Train ``model`` (an SNGP) on ``data`` with the moment-matching loss.

    Args:
        model: a module with ``mm_loss`` (:class:`~jmbrl.models.SNGP`, ``NeuralLinear``).
        data: :class:`DistillData` (or the 4-tuple ``(inputs, mean, cov, groups)``).
        config: :class:`DistillConfig` (default settings when None).
        key: PRNG key for init, the split and the shuffles (default ``key(0)``).
        variables: start from these instead of ``model.init``.
        log: called with a progress line every ``config.log_every`` epochs (None: silent).

    Raises:
        ValueError: invalid data or split (see :func:`validate_distillation_data`,
            :func:`split_rows`), or a model whose ``out_dim`` is not the action dimension.
        FloatingPointError: a non-finite loss (divergence).
    """
    config = DistillConfig() if config is None else config
    data = validate_distillation_data(*data)
    check_target_width(model, data.target_mean.shape[1], "the target actions")
    key = jax.random.key(0) if key is None else key
    key_init, key_split, key_epochs = jax.random.split(key, 3)
    train_idx, eval_idx = split_rows(data.groups, config.eval_fraction, config.split_by, key_split)
    dtype = jnp.result_type(float)
    arrays = [jnp.asarray(a, dtype) for a in data[:3]]
    x_tr, m_tr, c_tr = (a[train_idx] for a in arrays)
    x_ev, m_ev, c_ev = (a[eval_idx] for a in arrays)
    if variables is None:
        variables = model.init(key_init, x_tr[:1])
    fitted = train_loop(
        functools.partial(mm_loss, model),
        variables,
        (x_tr, m_tr, c_tr),
        (x_ev, m_ev, c_ev),
        config,
        key_epochs,
        log,
        name="mm epoch",
        hint="lower the learning rate, or floor tiny target covariances",
    )
    return DistillResult(**fitted._asdict(), train_index=train_idx, eval_index=eval_idx)


def distilled_policy(
    model,
    variables: Any,
    state_dim: int,
    angle_dims: Sequence[int] = (),
    low: float = -math.inf,
    high: float = math.inf,
) -> PolicyModel:
    """The distilled policy: ``model`` with its fitted ``variables`` as an SNGP
    :class:`~jmbrl.agents.sngp_policy.PolicyModel` (act with
    :func:`~jmbrl.agents.sngp_policy.as_policy`, save with
    :func:`~jmbrl.agents.sngp_policy.save_sngp_policy`).

    Args:
        model: the module :func:`fit_moment_matching` trained.
        variables: its fitted variables (:attr:`DistillResult.variables`).
        state_dim: ``n``, the width of the states ``x [n]`` the policy acts on.
        angle_dims: the state dimensions the data's inputs encode as sin/cos
            (:func:`jmbrl.models.transforms.encode_angles`; ``()``: the inputs are the states).
        low, high: the action bounds the predictive mean is clipped to.

    Returns:
        A :class:`PolicyModel` with identity whitenings (``[n + len(angle_dims)]`` inputs,
        ``[m]`` actions): the moment-matching fit is on the unwhitened data.
    """
    angle_dims = tuple(int(d) for d in angle_dims)
    params = PolicyParams(
        variables,
        identity_whitening(int(state_dim) + len(angle_dims)),
        identity_whitening(int(model.out_dim)),
    )
    return PolicyModel(model, params, angle_dims, float(low), float(high))
