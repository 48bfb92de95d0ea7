"""Gain tuning: a differentiable closed-loop cost, optimised on a stable parametrisation.

One job a module, each importing only the ones above it in this list:

- ``problem``: ``LossWeights``, ``TuningProblem``, ``make_problem``, the paper's circles and
  their encoder phases, the linearised drives of the margin check (their ranges,
  ``drive_ranges``, are ``studies.montecarlo``'s);
- ``cost``: the rollouts' residuals, the cost terms, CVaR, the loop margins and their penalty,
  ``closed_loop_cost``;
- ``kernels``: the objective and residuals on the stable coordinates (forward-mode gradient)
  and their compiled, cached ``Kernels``;
- ``spread``: the kernels of a problem whose plants are spread over several JAX processes;
- ``region``: the stable region the tuners search, the margin check, the recorder of
  iterates, the initial gains slowed to the margins;
- ``optimisers``: ``tune_gains`` (Gauss-Newton, optax Adam and L-BFGS);
- ``baseline``: ``tune_gains_cmaes``, the gradient-free CMA-ES baseline;
- ``evaluate``: ``evaluate_gains``, the nominal plant's metrics of gains.

The names below are this package's interface: ``from fivebar_jax.studies import tuning`` and
``tuning.tune_gains`` (and every other name here) reach them without naming the module.
"""

from fivebar_jax.studies.montecarlo import DRIVE_MODES, drive_ranges
from fivebar_jax.studies.tuning.problem import (DEFAULT_PERIODS, RISKS, LossWeights,
                                                TuningProblem, encoder_phases,
                                                linearised_drives, make_problem,
                                                paper_circles, with_margin_plants)
from fivebar_jax.studies.tuning.cost import (MICRON, TERMS, closed_loop_cost, cost_terms,
                                             cvar, loop_margins, margin_residuals,
                                             plant_costs, residual_vector,
                                             residuals_and_summary, risk_of, signal_residuals,
                                             signals, trajectory_residuals)
from fivebar_jax.studies.tuning.kernels import (Kernels, forward_gradient, kernels,
                                                make_objective, make_residuals,
                                                stable_in_jit)
from fivebar_jax.studies.tuning.spread import SpreadKernels, local_problem, spread_kernels
from fivebar_jax.studies.tuning.region import (MarginCheck, active_bounds,
                                               controller_configs, slowed_to_margins)
# the tests and benchmarks build the tuners' region of a problem as the tuners do
from fivebar_jax.studies.tuning.region import _region  # noqa: F401
from fivebar_jax.studies.tuning.optimisers import OPTIMIZERS, tune_gains
from fivebar_jax.studies.tuning.baseline import tune_gains_cmaes
from fivebar_jax.studies.tuning.evaluate import evaluate_gains

__all__ = ["DEFAULT_PERIODS", "DRIVE_MODES", "RISKS", "LossWeights", "TuningProblem",
           "drive_ranges", "encoder_phases", "linearised_drives", "make_problem",
           "paper_circles", "with_margin_plants", "MICRON", "TERMS", "closed_loop_cost",
           "cost_terms", "cvar", "loop_margins", "margin_residuals", "plant_costs",
           "residual_vector", "residuals_and_summary", "risk_of", "signal_residuals",
           "signals", "trajectory_residuals", "Kernels",
           "forward_gradient", "kernels", "make_objective", "make_residuals",
           "stable_in_jit", "SpreadKernels", "local_problem", "spread_kernels",
           "MarginCheck", "active_bounds", "controller_configs",
           "slowed_to_margins", "OPTIMIZERS", "tune_gains", "tune_gains_cmaes",
           "evaluate_gains"]
