"""Model steps ``step(key, x [n], u [m]) -> x_next [n]``: the env's dynamics or a learned model."""

from __future__ import annotations

import jax

__all__ = ["check_model_fits_env", "env_step", "mean_dynamics", "model_step"]


def env_step(env):
    """The true dynamics of a jmbrl env as a model step (the key is ignored)."""

    def step(key, x, u):
        del key
        return env.dynamics(env.params, x, u)

    return step


def model_step(dm, mode: str = "mean"):
    """A :class:`~jmbrl.models.dynamics.DynamicsModel` as a model step: its predictive mean
    (``mode="mean"``) or one draw from its predictive Gaussian (``mode="sample"``)."""
    from jmbrl.inference.linalg import cholesky
    from jmbrl.models.dynamics import predict

    if mode not in ("mean", "sample"):
        raise ValueError(f"mode must be 'mean' or 'sample', got {mode!r}")

    def step(key, x, u):
        mean, cov = predict(dm, x, u)
        if mode == "mean":
            return mean
        chol = cholesky(cov).factor  # jitter ladder; flagged, not raised, under jit
        return mean + chol @ jax.random.normal(key, mean.shape, mean.dtype)

    return step


def mean_dynamics(dm):
    """``f(x [n], u [m]) -> mean [n]``: the model's predictive mean as deterministic dynamics
    (for :class:`jmbrl.control.Problem`; ``as_stochastic_dynamics`` keeps the covariance)."""
    from jmbrl.models.dynamics import predict

    def f(x, u):
        return predict(dm, x, u)[0]

    return f


def check_model_fits_env(dm, env, name: str = "the dynamics model") -> None:
    """Raise ``ValueError`` naming both sizes when ``dm`` does not model ``env``'s states and
    actions (state size, action size, angle dimensions)."""
    n = int(dm.target_whitening.mean.shape[-1])
    inputs = int(dm.input_whitening.mean.shape[-1])
    want_inputs = env.state_size + len(env.angle_dims) + env.action_size
    if n != env.state_size or inputs != want_inputs:
        raise ValueError(
            f"{name} maps {inputs} inputs to {n}-dim states, but {type(env).__name__} has "
            f"{env.state_size}-dim states and {env.action_size}-dim actions "
            f"({want_inputs} inputs with its angles encoded)"
        )
    if tuple(dm.spec.angle_dims) != tuple(env.angle_dims):
        raise ValueError(
            f"{name} encodes the angles {tuple(dm.spec.angle_dims)}, the env's angles are "
            f"{tuple(env.angle_dims)}"
        )
