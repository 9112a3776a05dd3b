"""The loop layer: the pieces every model-based experiment needs, written once.

**The contract.** Everything here speaks two signatures, on the *physical state* (not the
observation):

* a **policy** ``policy(key, x [n], t) -> u [m]``: ``key`` a PRNG key for this step (ignore it
  when deterministic), ``t`` the integer time step (may be traced);
* a **model step** ``step(key, x [n], u [m]) -> x_next [n]``: the true dynamics (ignores the
  key, :func:`env_step`) or a learned model (its mean, or a draw from its predictive,
  :func:`model_step`).

Adapters bring everything else to it, once: :func:`from_observation` (SAC and any policy on
observations), ``TVLGC.as_policy()`` (I2C's controllers), ``jmbrl.agents.dagger.mixture_policy``
(their mixture), ``jmbrl.agents.sngp_policy.as_policy`` (a distilled SNGP policy),
:func:`uniform` (random actions) and :func:`dithered` (any of them plus white or smooth,
coloured noise, clipped to the env's bound). A batch of policies, one per initial state (the
I2C controllers), is a :class:`PerState`.

**One roll-out.** :func:`jmbrl.envs.rollout_model` is the one state-space roll-out with one key
scheme (``key_model, key_policy = split(key)``; step ``t`` gives the policy
``fold_in(key_policy, t)`` and the model ``fold_in(key_model, t)``, the same keys
:func:`jmbrl.envs.rollout` gives its policy). :func:`collect` gathers transitions with it in
the environment or in a model, :func:`evaluate` measures returns and success from fixed
initial states, and a :class:`TransitionBuffer` holds data with a fixed capacity (FIFO).

**The closed loop.** :func:`iterate` (:mod:`jmbrl.loop.mbrl`) is one iteration of thesis
Fig. 5.1 on any model given as a pure ``fit``/``dynamics`` pair (:class:`LoopSpec`): fit on
all data, plan with I2C on the model, act in the true system (counted, added to the data),
evaluate.

**Stored runs.** :func:`load_run` reads a run directory (``runs/<name>/<ts>/``): its
settings, metrics, and its policies and models, per iteration for the loop
(:mod:`jmbrl.loop.runs`).

**Facts on the env.** ``env.action_bound``, ``env.angle_dims``, ``env.state_size``,
``env.dynamics(params, x, u)`` and ``env.success(states, dones)`` (the env's one definition of
"swung up and held") live on :class:`jmbrl.envs.base.FunctionalEnv`.

Example (a learned model's controllers judged in the true env)::

    env = jmbrl.envs.make("Pendulum-v0")
    data, _ = collect(env, dithered(uniform(env), env, std=1.0, correlation=0.9), key, 50)
    ...  # fit a model on data.states, data.actions, data.next_states
    result = evaluate(env, PerState.controllers(controllers), x0)
    print(result.returns.mean(), result.success.sum())
"""

from jmbrl.loop.buffer import BufferRows, TransitionBuffer
from jmbrl.loop.collect import Collected, Transitions, collect, noise_sequence
from jmbrl.loop.evaluate import (
    Evaluation,
    EvaluationKeys,
    evaluate,
    evaluation_keys,
    initial_states,
)
from jmbrl.loop.loop import (
    Distill,
    Exploration,
    IterationInfo,
    Kept,
    Loop,
    LoopState,
    RunResult,
    Until,
    explore,
    make_loop,
    run,
)
from jmbrl.loop.mbrl import (
    IterateResult,
    Iteration,
    LoopSpec,
    iterate,
    real_transitions,
    state_error,
)
from jmbrl.loop.policies import PerState, caught, dithered, from_observation, uniform
from jmbrl.loop.runs import StoredRun, load_run
from jmbrl.loop.starts import nearest_rows, spread_bounds, spread_states
from jmbrl.loop.steps import check_model_fits_env, env_step, mean_dynamics, model_step

__all__ = [
    "StoredRun",
    "load_run",
    "BufferRows",
    "Collected",
    "Distill",
    "Evaluation",
    "EvaluationKeys",
    "Exploration",
    "IterateResult",
    "Iteration",
    "IterationInfo",
    "Kept",
    "Loop",
    "LoopSpec",
    "LoopState",
    "PerState",
    "RunResult",
    "TransitionBuffer",
    "Transitions",
    "Until",
    "check_model_fits_env",
    "caught",
    "collect",
    "dithered",
    "env_step",
    "evaluate",
    "evaluation_keys",
    "explore",
    "from_observation",
    "initial_states",
    "iterate",
    "make_loop",
    "mean_dynamics",
    "model_step",
    "nearest_rows",
    "noise_sequence",
    "real_transitions",
    "run",
    "spread_bounds",
    "spread_states",
    "state_error",
    "uniform",
]
