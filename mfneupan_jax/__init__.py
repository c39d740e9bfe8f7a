"""MfNeuPAN-JAX: proactive multi-frame point-cloud navigation (DUNE + NRMP + PAN) in JAX.

Submodules: :mod:`~mfneupan_jax.robot` (geometry, unicycle), :mod:`~mfneupan_jax.dune` (the
distance encoder), :mod:`~mfneupan_jax.nrmp` (the MPC solver), :mod:`~mfneupan_jax.path`
(reference routes), :mod:`~mfneupan_jax.planner` (PAN and the control step),
:mod:`~mfneupan_jax.perception`, :mod:`~mfneupan_jax.prediction` and
:mod:`~mfneupan_jax.multiframe` (the multi-frame point set), :mod:`~mfneupan_jax.sim` (IR-SIM, the
batched MJX rollouts of :mod:`~mfneupan_jax.sim.mjx_env`, the statistics of closed-loop results),
:mod:`~mfneupan_jax.tuning` (weight tuning on those rollouts), :mod:`~mfneupan_jax.plots` (figures
of results; imports matplotlib, so it is not imported here).
"""

from mfneupan_jax.config import ConfigError, from_dict, to_dict
from mfneupan_jax.dune import DuneConfig, DuneParams, DuneTrainConfig, dune_mu, load_dune, train_dune
from mfneupan_jax.multiframe import MfNeuPAN, MultiFrameConfig
from mfneupan_jax.nrmp import NRMPConfig, NRMPProblem, NRMPSolution, NRMPWeights
from mfneupan_jax.path import RefPath
from mfneupan_jax.perception import PerceptionConfig, perceive
from mfneupan_jax.planner import (
    Planner,
    PlannerConfig,
    PlannerOutput,
    PlannerParams,
    PlannerState,
    PlannerWeights,
    init_state,
    make_path,
    step,
    step_jit,
)
from mfneupan_jax.prediction import PredictionConfig, predict
from mfneupan_jax.robot import Robot, linearize, make_robot, point_polygon_distance, unicycle_step

__version__ = "0.1.0"

__all__ = [
    "ConfigError", "from_dict", "to_dict",
    "DuneConfig", "DuneParams", "DuneTrainConfig", "dune_mu", "load_dune", "train_dune",
    "MfNeuPAN", "MultiFrameConfig",
    "NRMPConfig", "NRMPProblem", "NRMPSolution", "NRMPWeights",
    "RefPath",
    "PerceptionConfig", "perceive",
    "Planner", "PlannerConfig", "PlannerOutput", "PlannerParams", "PlannerState", "PlannerWeights",
    "init_state", "make_path", "step", "step_jit",
    "PredictionConfig", "predict",
    "Robot", "linearize", "make_robot", "point_polygon_distance", "unicycle_step",
]
