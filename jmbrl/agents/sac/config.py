"""The settings of the SAC expert: :class:`SACConfig`, checked when it is built."""

from __future__ import annotations

import dataclasses
import math

__all__ = ["BRAX_ALPHA_LR", "SACConfig"]

#: brax's fixed Adam step size of log(alpha) (brax/training/agents/sac/train.py).
BRAX_ALPHA_LR = 3e-4


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Settings of :func:`~jmbrl.agents.sac.train_sac` (defaults: the thesis's Qube-500 agent,
    §4.1.3). A bad setting raises one ``ValueError`` at construction, naming the field(s).

    Attributes:
        num_timesteps: environment steps (thesis: 240 epochs x 2000).
        episode_length: episode length / horizon in steps (0: the env's horizon).
        hidden_layer_sizes: hidden units of actor and critics.
        learning_rate: Adam learning rate of actor and critics.
        tau: soft target update coefficient.
        discounting: discount factor gamma.
        batch_size: minibatch size of each gradient step.
        min_replay_size: replay pre-fill before training (initial policy).
        max_replay_size: replay buffer capacity.
        num_envs: parallel environments (env steps per training step).
        grad_updates_per_step: gradient steps per training step.
        reward_scaling: reward multiplier in the critic target.
        normalize_observations: running mean/std observation normaliser.
        num_evals: evaluations during training (the learning curve points).
        num_eval_envs: episodes per evaluation.
        deterministic_eval: evaluate the deterministic policy.
        seed: PRNG seed.
        alpha_learning_rate: Adam step size of log(alpha) (brax: 3e-4; thesis Qube-500: 5e-5).
        target_entropy: entropy target of alpha (nan: brax's -0.5 * action size; SB3: -action size).
    """

    num_timesteps: int = 480_000
    episode_length: int = 0
    hidden_layer_sizes: tuple[int, ...] = (64, 64)
    learning_rate: float = 3e-4
    tau: float = 0.005
    discounting: float = 0.99
    batch_size: int = 256
    min_replay_size: int = 3000
    max_replay_size: int = 500_000
    num_envs: int = 1
    grad_updates_per_step: int = 1
    reward_scaling: float = 1.0
    normalize_observations: bool = False
    num_evals: int = 20
    num_eval_envs: int = 10
    deterministic_eval: bool = True
    seed: int = 0
    alpha_learning_rate: float = BRAX_ALPHA_LR
    target_entropy: float = math.nan

    def __post_init__(self):
        for key in (
            "num_timesteps",
            "batch_size",
            "max_replay_size",
            "num_envs",
            "grad_updates_per_step",
            "num_eval_envs",
        ):
            if getattr(self, key) < 1:
                raise ValueError(f"SACConfig.{key} must be >= 1, got {getattr(self, key)}")
        if self.episode_length < 0:
            raise ValueError(f"SACConfig.episode_length must be >= 0, got {self.episode_length}")
        if self.num_evals < 2:
            raise ValueError(
                f"SACConfig.num_evals must be >= 2 (initial + final), got {self.num_evals}"
            )
        if not 0 <= self.min_replay_size < self.num_timesteps:
            raise ValueError(
                "SACConfig.min_replay_size must be in [0, num_timesteps), got "
                f"{self.min_replay_size} with num_timesteps {self.num_timesteps} (no training "
                "would happen)"
            )
        if not self.hidden_layer_sizes or min(self.hidden_layer_sizes) < 1:
            raise ValueError(
                f"SACConfig.hidden_layer_sizes must be positive, got {self.hidden_layer_sizes}"
            )
        for key in ("learning_rate", "tau", "discounting", "reward_scaling"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"SACConfig.{key} must be finite and > 0, got {value}")
        if not (math.isfinite(self.alpha_learning_rate) and self.alpha_learning_rate >= 0):
            raise ValueError(
                "SACConfig.alpha_learning_rate must be finite and >= 0, got "
                f"{self.alpha_learning_rate}"
            )
        if math.isinf(self.target_entropy):
            raise ValueError(
                f"SACConfig.target_entropy must be finite or nan, got {self.target_entropy}"
            )
        if self.tau > 1 or self.discounting > 1:
            raise ValueError(
                f"SACConfig.tau and discounting must be <= 1, got {self.tau}, {self.discounting}"
            )
