"""Stored policies (SAC, SNGP, I2C controllers, their mixture) loaded as state policies.

``load_stored_policy(kind, path, env_id)`` returns a :class:`StoredPolicy` whose ``policy``
follows the loop's contract ``policy(key, x, t) -> u`` (or, for controllers that each act
from their own initial state, ``policy(key, x, t, row)`` with ``per_row`` the stacked
controllers; :meth:`StoredPolicy.as_loop_policy` wraps that in a
:class:`~jmbrl.loop.PerState`). A missing file raises ``FileNotFoundError``, a file of the
wrong kind or shape ``ValueError``, each naming the file. An ``env_id`` other than the one the
checkpoint records, or (SAC) an environment whose observation/action sizes differ from the
checkpoint's, raises ``ValueError`` naming both.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "StoredControllers",
    "StoredPolicy",
    "env_for",
    "load_controllers",
    "load_stored_policy",
    "save_controllers",
]


@dataclasses.dataclass(frozen=True)
class StoredPolicy:
    """A policy on the *state*: ``policy(key, x, t) -> u``, or with ``per_row`` (a pytree with
    one entry per initial state, e.g. the TVLGCs) ``policy(key, x, t, row)``; ``env_id`` /
    ``reward`` recorded with it (or None); ``x0`` fixed initial states (tvlgc, mixture) or
    None; ``env_params`` the env's parameters it was trained with (None in checkpoints older
    than that record): :meth:`make_env` builds that env."""

    policy: object
    env_id: str | None
    reward: str | None
    x0: np.ndarray | None
    label: str
    per_row: object = None
    env_params: dict | None = None  # the physics it was trained on (jmbrl.utils.physics)

    def make_env(self, reward: str | None = None):
        """The env to run it in: its ``env_id`` (with ``reward``, default the recorded one)
        on the recorded physics (:func:`jmbrl.utils.physics.with_params`; the id's defaults
        for a checkpoint that records none)."""
        from jmbrl.utils.physics import with_params

        if not self.env_id:
            raise ValueError("this stored policy records no env_id; make its env yourself")
        return with_params(env_for(self.env_id, reward or self.reward), self.env_params)

    def as_loop_policy(self):
        """The policy as :func:`jmbrl.loop.collect` / :func:`~jmbrl.loop.evaluate` take it."""
        if self.per_row is None:
            return self.policy
        from jmbrl.loop.policies import PerState

        return PerState(lambda row: lambda k, x, t: self.policy(k, x, t, row), self.per_row)


class StoredControllers(NamedTuple):
    """What :func:`load_controllers` returns; unpacks as ``controller, arrays, env_id``.

    Attributes:
        controller: the :class:`~jmbrl.control.TVLGC` ``[C, T, ...]`` (``C`` controllers,
            ``T`` steps; its bounds if the file holds ``low`` / ``high``).
        arrays: every array of the file by name (``K``, ``k``, ``cov``, ``x0 [C, n]`` and
            what else i2c-pendulum wrote, e.g. ``state_mean``, ``state_cov``, ``reward``).
        env_id: the recorded environment id (``"Pendulum-v0"`` for files that record none).
    """

    controller: Any
    arrays: dict[str, np.ndarray]
    env_id: str


def env_for(env_id: str, reward: str | None):
    """The env a stored policy of ``env_id`` runs in: ``make(env_id, reward=reward or the
    id's registered stored_reward)`` for envs whose factory takes a ``reward`` (the Qube:
    ``"modified"``), ``make(env_id)`` for the others
    (:attr:`jmbrl.envs.EnvSpec.stored_reward`).

    Raises:
        ValueError: an unknown id (listing the valid ones).
    """
    from jmbrl.envs import make, spec

    default = spec(env_id).stored_reward
    if default is None:
        return make(env_id)
    return make(env_id, reward=reward or default)


def _not_controllers(path: Path, reason: str) -> ValueError:
    return ValueError(
        f"{path} is not a controllers .npz written by i2c-pendulum ({reason}; expected a NumPy "
        ".npz archive of the arrays K, k, cov and x0)"
    )


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    """The arrays of the .npz at ``path``; a ValueError naming it if it is not one.

    numpy's own message for a foreign file (a pickle, a text file) suggests ``allow_pickle``,
    which would be unsafe advice for a file of unknown origin; it is replaced here.
    """
    try:
        npz = np.load(path, allow_pickle=False)
    except Exception as err:  # a truncated or foreign file: many numpy error types
        if "pickle" in str(err):  # numpy: neither .npz nor .npy, so it would try unpickling
            raise _not_controllers(path, "it is neither a .npz nor a .npy file") from None
        raise _not_controllers(path, f"unreadable: {type(err).__name__}: {err}") from None
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise _not_controllers(path, f"it is a single .npy array of shape {np.shape(npz)}")
    try:
        with npz:  # closed at once (no ResourceWarning)
            return dict(npz)
    except Exception as err:  # a damaged member, or object arrays (pickled)
        if "pickle" in str(err):
            raise _not_controllers(path, "it holds object (pickled) arrays") from None
        raise _not_controllers(path, f"damaged: {type(err).__name__}: {err}") from None


def save_controllers(
    path,
    result,
    x0,
    env_cost,
    env_id: str = "Pendulum-v0",
    reward: str | None = None,
    catch=None,
    env=None,
) -> None:
    """Write the closed-loop TVLGCs of an I2C ``result``, their ``x0``, the smoothed state
    marginals (for the mixture), ``env_cost``, the env (id, reward kind and, given ``env``,
    its parameters: :func:`jmbrl.utils.physics.env_params`, as JSON in ``env_params``) and the
    :class:`jmbrl.control.Catch` that balanced with them (``catch_K``, ``catch_goal``,
    ``catch_zone``, ``catch_converged``; none when ``catch`` is None; with a leading axis of
    one catch per controller when ``catch.K`` is ``[C, m, n]``, as
    ``LoopSpec.keep_validated`` hands them out) atomically, as :func:`load_controllers` and
    :func:`load_stored_policy` read them."""
    import io
    import json

    import jax

    from jmbrl.utils.io import atomic_write_bytes

    buf = io.BytesIO()
    ctrl = jax.tree.map(np.asarray, result.controller)
    n = ctrl.K.shape[-1]
    bounds = {k: v for k, v in (("low", ctrl.low), ("high", ctrl.high)) if v is not None}
    recorded = {}
    if env is not None:
        from jmbrl.utils.physics import env_params

        recorded["env_params"] = np.asarray(json.dumps(env_params(env)))
    np.savez(
        buf,
        K=ctrl.K,
        k=ctrl.k,
        cov=ctrl.cov,
        **bounds,
        x0=np.asarray(x0),
        state_mean=np.asarray(result.posterior.mean[..., :n]),
        state_cov=np.asarray(result.posterior.cov[..., :n, :n]),
        env_cost=np.asarray(env_cost),
        env_id=np.asarray(env_id),
        **({} if reward is None else {"reward": np.asarray(reward)}),
        **({} if catch is None else _catch_arrays(catch)),
        **recorded,
    )  # fmt: skip
    atomic_write_bytes(path, buf.getvalue())


def _catch_arrays(catch) -> dict[str, np.ndarray]:
    """``catch_<field>`` arrays of one :class:`jmbrl.control.Catch` (its JSON values) or of
    per-controller rows (``K [C, m, n]``, as they are)."""
    if np.ndim(catch.K) == 3:
        return {f"catch_{k}": np.asarray(v) for k, v in catch._asdict().items()}
    return {f"catch_{k}": np.asarray(v) for k, v in catch.as_dict().items()}


def load_controllers(path: Path) -> StoredControllers:
    """:class:`StoredControllers` ``(TVLGC, arrays, env_id)`` of the ``controllers.npz``
    written by ``i2c-pendulum``.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: a file that is not such an archive, or lacks or mis-shapes its arrays.
    """
    import jax.numpy as jnp

    from jmbrl.control import TVLGC

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"no I2C controllers at {path} (expected controllers.npz written by i2c-pendulum)"
        )
    data = _read_npz(path)
    missing = [k for k in ("K", "k", "cov", "x0") if k not in data]
    if missing:
        raise ValueError(f"{path} lacks the arrays {missing} of I2C controllers")
    K, k = data["K"], data["k"]
    if K.ndim != 4 or k.shape != K.shape[:3] or data["x0"].shape != (K.shape[0], K.shape[-1]):
        raise ValueError(
            f"{path}: inconsistent controller shapes K {K.shape}, k {k.shape}, "
            f"x0 {data['x0'].shape} (expected [C, T, m, n], [C, T, m], [C, n])"
        )
    ctrl = TVLGC(
        jnp.asarray(K),
        jnp.asarray(k),
        jnp.asarray(data["cov"]),
        jnp.asarray(data["low"]) if "low" in data else None,
        jnp.asarray(data["high"]) if "high" in data else None,
    )
    env_id = str(data["env_id"]) if "env_id" in data else "Pendulum-v0"
    return StoredControllers(ctrl, data, env_id)


def _check_env_id(path: Path, recorded: str | None, env_id: str) -> None:
    """A ValueError when the caller's ``env_id`` is not the one the checkpoint records."""
    if env_id and recorded and env_id != recorded:
        raise ValueError(
            f"the policy at {path} was trained on {recorded}, not {env_id} (leave env_id "
            f"empty for the recorded one, or pass env_id={recorded!r})"
        )


def _check_sac_fits_env(path: Path, spec: dict, env, env_id: str) -> None:
    """A ValueError naming both when ``env``'s observation/action sizes are not the SAC
    checkpoint's. (The action bound is not compared: ``save_policy`` may record a deliberate
    ``scale``, and the policy emits actions within it either way.)"""
    want = (int(spec["observation_size"]), int(spec["action_size"]))
    got = (int(env.observation_size), int(env.action_size))
    if got != want:
        raise ValueError(
            f"the SAC policy at {path} (env {spec.get('env_id') or 'not recorded'}) has "
            f"observation and action sizes {want}; {env_id} has {got}"
        )


def _recorded_env(path: Path, env_id: str, reward: str | None, physics: dict | None):
    """The env of ``env_id`` on the recorded ``physics`` (the id's defaults when None): what
    a stored policy's catch and observations are computed in."""
    from jmbrl.utils.physics import with_params

    try:
        return with_params(env_for(env_id, reward), physics)
    except (TypeError, ValueError) as err:
        raise ValueError(
            f"{path}: its recorded env parameters do not fit {env_id}: {err}"
        ) from None


def _npz_env_params(path: Path, data: dict) -> dict | None:
    """The ``env_params`` a ``controllers.npz`` records (JSON), or None."""
    import json

    if "env_params" not in data:
        return None
    try:
        return json.loads(str(data["env_params"]))
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: its env_params are not valid JSON: {err}") from None


def _stored_catch(path: Path, data: dict):
    """The :class:`jmbrl.control.Catch` a ``controllers.npz`` holds (``catch_*``), or None."""
    from jmbrl.control import Catch

    names = [f"catch_{k}" for k in Catch._fields]
    present = [k for k in names if k in data]
    if not present:
        return None
    if len(present) != len(names):
        raise ValueError(f"{path} holds {present} but not all of {names} (a damaged file)")
    if np.ndim(data["catch_K"]) == 3:  # one catch per controller (LoopSpec.keep_validated)
        import jax.numpy as jnp

        rows = Catch(*(jnp.asarray(data[k]) for k in names))
        count = int(np.shape(data["K"])[0])
        if any(np.shape(leaf)[:1] != (count,) for leaf in rows):
            raise ValueError(f"{path}: its catch rows are not one per controller ({count})")
        return rows
    return Catch.from_dict({k[len("catch_") :]: data[k] for k in names})


def load_stored_policy(kind: str, path: str, env_id: str = "") -> StoredPolicy:
    """Load a stored policy of ``kind`` (sac, sngp, tvlgc, mixture) as a state policy.

    ``env_id``: the environment the caller will run it in ("" for the one the checkpoint
    records). It must be the recorded one when the checkpoint records one; a SAC checkpoint
    that records none needs it, and the environment's sizes must be the checkpoint's.

    Raises:
        FileNotFoundError: a missing file.
        ValueError: a file of the wrong kind, shape or environment, naming the file.
    """
    import jax.numpy as jnp

    path = Path(path)
    if kind == "sac":
        from jmbrl.agents.sac import load_policy

        make_policy, params, spec = load_policy(path)
        recorded = spec.get("env_id")
        _check_env_id(path, recorded, env_id)
        env_id = recorded or env_id
        reward = spec.get("extra", {}).get("reward")
        if not env_id:
            raise ValueError(f"SAC checkpoint {path} records no env_id; pass env_id")
        from jmbrl.loop import from_observation

        physics = spec.get("env_params")
        _check_sac_fits_env(path, spec, env_for(env_id, reward), env_id)  # sizes first
        env = _recorded_env(path, env_id, reward, physics)
        policy = from_observation(env, make_policy(params, deterministic=True))
        return StoredPolicy(policy, env_id, reward, None, "SAC", env_params=physics)
    if kind == "sngp":
        from jmbrl.agents.sngp_policy import as_policy, load_sngp_policy

        pm, info = load_sngp_policy(path)
        _check_env_id(path, info.get("env_id"), env_id)
        policy, label = as_policy(pm), "SNGP"
        if "catch" in info:  # an mbrl run's policy, balanced near upright as it acted
            from jmbrl.control import Catch
            from jmbrl.loop.policies import caught

            try:
                catch = Catch.from_dict(info["catch"])
            except (TypeError, ValueError) as err:
                raise ValueError(f"the policy at {path}: {err}") from None
            env = _recorded_env(path, info["env_id"], info.get("reward"), info.get("env_params"))
            policy = caught(env, policy, catch)
            label = f"SNGP with the LQR catch within {float(catch.zone):.2f} rad"
        return StoredPolicy(
            policy,
            info.get("env_id"),
            info.get("reward"),
            None,
            label,
            env_params=info.get("env_params"),
        )
    ctrl, data, recorded = load_controllers(path)
    _check_env_id(path, recorded, env_id)
    env_id = recorded
    x0 = np.asarray(data["x0"])
    physics = _npz_env_params(path, data)
    if kind == "tvlgc":
        # controller i acts from its own initial state: the batch axis is the controller's
        def policy(key, x, t, c):
            return c.as_policy()(key, x, t)

        reward = str(data["reward"]) if "reward" in data else None
        catch = _stored_catch(path, data)
        label = "I2C TVLGC"
        rows = ctrl
        if catch is not None:  # balanced near upright by the LQR the loop acted with
            from jmbrl.loop.policies import caught

            env = _recorded_env(path, env_id, reward, physics)
            zone = float(np.max(np.asarray(catch.zone)))
            label = f"I2C TVLGC with the LQR catch within {zone:.2f} rad"
            if np.ndim(catch.K) == 3:  # each controller with the catch it acted with
                rows = (ctrl, catch)

                def policy(key, x, t, row):
                    return caught(env, row[0].as_policy(), row[1])(key, x, t)

                label += " (one per controller)"
            else:

                def policy(key, x, t, c):
                    return caught(env, c.as_policy(), catch)(key, x, t)

        return StoredPolicy(policy, env_id, reward, x0, label, per_row=rows, env_params=physics)
    from jmbrl.agents.dagger import Mixture, mixture_policy

    for name in ("state_mean", "state_cov"):
        if name not in data:
            raise ValueError(
                f"{path} lacks {name}: re-run i2c-pendulum (older files hold the controllers "
                "only, not the state marginals the mixture weights need)"
            )
    mix = Mixture(
        ctrl,
        jnp.asarray(data["state_mean"]),
        jnp.asarray(data["state_cov"]),
        jnp.zeros((ctrl.K.shape[0],), jnp.asarray(data["state_mean"]).dtype),
        jnp.asarray(0.0),
    )
    return StoredPolicy(
        mixture_policy(mix), env_id, None, x0, "mixture of I2C controllers", env_params=physics
    )
