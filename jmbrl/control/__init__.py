"""Control: I2C trajectory optimisation, time-varying linear Gaussian controllers, temperature
strategies, and the LQR / iLQR baselines.

* :mod:`jmbrl.control.i2c` — :class:`Problem`, :class:`I2CConfig`, :func:`make_i2c` (one
  ``solve``) and :func:`make_i2c_solver` (``init``/``update``/``result`` to step it).
* :mod:`jmbrl.control.i2c_parallel` — the time-parallel I2C iteration
  (``I2CConfig(time_parallel=True)``).
* :mod:`jmbrl.control.controllers` — :class:`TVLGC`.
* :mod:`jmbrl.control.temperature` — ``Constant``, ``Polyak``, ``MaximumLikelihood``,
  ``KLConstrained``, ``QuadraticModel``, ``Annealing``.
* :mod:`jmbrl.control.lqr` — :func:`lqr` (finite-horizon Riccati), :func:`ilqr`,
  :class:`LinearController`.
* :mod:`jmbrl.control.catch` — :func:`balance_lqr` (the LQR of a model's linearisation at
  upright) and :func:`with_catch` (a policy switched to it near upright).
"""

from jmbrl.control import temperature
from jmbrl.control.catch import Catch, balance_lqr, with_catch
from jmbrl.control.controllers import TVLGC, constant_controller
from jmbrl.control.i2c import (
    I2CConfig,
    I2CMetrics,
    I2CPasses,
    I2CResult,
    I2CSolver,
    I2CState,
    Problem,
    initial_controller,
    make_i2c,
    make_i2c_solver,
    make_passes,
)
from jmbrl.control.lqr import (
    ILQRResult,
    LinearController,
    LQRSolution,
    ilqr,
    lqr,
    lqr_cost,
    lqr_expected_cost,
)

__all__ = [
    "Catch",
    "ILQRResult",
    "LQRSolution",
    "LinearController",
    "TVLGC",
    "I2CConfig",
    "I2CMetrics",
    "I2CPasses",
    "I2CResult",
    "I2CSolver",
    "I2CState",
    "Problem",
    "balance_lqr",
    "constant_controller",
    "ilqr",
    "initial_controller",
    "lqr",
    "lqr_cost",
    "lqr_expected_cost",
    "make_i2c",
    "make_i2c_solver",
    "make_passes",
    "with_catch",
    "temperature",
]
