"""MfNeuPAN-JAX: proactive multi-frame point-cloud navigation (DUNE + NRMP + PAN) in JAX."""

from mfneupan_jax.config import ConfigError, from_dict, to_dict
from mfneupan_jax.robot import Robot, linearize, make_robot, point_polygon_distance, unicycle_step

__version__ = "0.1.0"
