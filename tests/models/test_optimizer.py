"""The training optimiser's step-size schedules (``jmbrl.models.train.make_optimizer``).

Reference: with a constant gradient Adam's bias-corrected step is exactly ``lr_k * sign(g)``
(``m_hat / sqrt(v_hat) = 1``), so the update sizes trace the schedule, here compared with
the closed-form cosine decay ``lr (alpha + (1 - alpha) (1 + cos(pi k / K)) / 2)``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from jmbrl.models.train import make_optimizer


@pytest.mark.parametrize("schedule", ["constant", "cosine"])
def test_update_sizes_follow_the_schedule(schedule):
    lr, total, alpha = 0.1, 20, 0.01
    opt = make_optimizer(lr, grad_clip=0.0, schedule=schedule, total_steps=total)
    params = jnp.zeros(3)
    grads = jnp.array([1.0, -2.0, 0.5])
    state = opt.init(params)
    sizes = []
    for _ in range(total + 3):
        updates, state = opt.update(grads, state, params)
        sizes.append(np.abs(np.asarray(updates)))
    k = np.arange(total + 3)
    if schedule == "constant":
        want = np.full(k.shape, lr)
    else:
        kk = np.minimum(k, total)
        want = lr * (alpha + (1 - alpha) * 0.5 * (1 + np.cos(np.pi * kk / total)))
    np.testing.assert_allclose(np.stack(sizes), np.repeat(want[:, None], 3, 1), rtol=1e-4)


def test_unknown_schedule_is_refused():
    with pytest.raises(ValueError, match="unknown lr_schedule 'step'"):
        make_optimizer(1e-3, 0.0, schedule="step")
