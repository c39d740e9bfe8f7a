"""The planner's static settings, :class:`PlannerConfig` (a hashable ``jax.jit`` argument).

Every field is documented on the class; ``__post_init__`` rejects inconsistent values with a
message naming the field, and :attr:`PlannerConfig.nrmp_config` derives NRMP's own config
(speed box, acceleration bounds, solver options) from it. Re-exported by
:mod:`mfneupan_jax.planner`, where the step that reads it lives.
"""

from __future__ import annotations

import dataclasses
import math

from mfneupan_jax import nrmp as nrmp_lib

__all__ = ["PlannerConfig"]


_NRMP_DEFAULT = nrmp_lib.NRMPConfig()
_NRMP_FIELDS = {f.name for f in dataclasses.fields(nrmp_lib.NRMPConfig)}
_NRMP_SOLVER_OPTIONS = (
    "iterations", "stages", "rho", "rho_hinge_factor", "sigma", "alpha", "scaling_iters",
    "polish_steps", "early_exit",
)


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Static planner settings (hashable: a static argument of ``jax.jit``).

    Defaults follow the reference's dynamic world for the diff robot.

    Attributes:
      receding: horizon ``T`` (control steps).
      step_time: ``dt`` in seconds.
      ref_speed: reference speed along the path (m/s).
      max_speed: ``[v, w]`` upper bounds; ``-max_speed[1]`` is the lower bound of ``w``.
      max_reverse_speed: lower bound of ``v`` is ``-max_reverse_speed`` (>= 0).
      reverse_heading_limit: NRMP (and the stall break) may reverse only while the robot's
        heading is within this angle (rad) of the reference heading; beyond it the lower bound
        of ``v`` is 0, and the robot turns toward the route instead of driving back along it
        blind (the lidar sees the front). Within ``approach_radius`` of the route end it may
        always reverse. ``pi``: always (the reference NeuPAN's rule).
      max_accel: ``[a_v, a_w]``; per-step rate limit ``max_accel * dt``.
      limit_first_accel: the plan's first control is rate-limited against the last executed
        action (``False``: only consecutive plan controls are, as in the reference NeuPAN, whose
        command may change at once anywhere in the speed box; IR-SIM's robot has no
        acceleration limit of its own).
      dune_max_num: ``N_d``, points kept for DUNE (the ``N_d`` nearest the robot beyond).
      nrmp_max_num: ``K``, points per horizon step in NRMP.
      dune_candidate_factor: ``0`` (default): DUNE runs on all ``N_d`` points of every horizon
        step; ``c > 0``: only on the ``c * K`` nearest by the exact polygon clearance (capped at
        ``N_d``), the same selection at a fraction of the network cost (see step 4 below).
      max_input_points: ``N``, static padded input size of :class:`Planner` (beyond it the
        ``N`` points nearest the robot are kept).
      iter_num: PAN iterations (static).
      iter_threshold: early stop when the nominal moves less than this (see module docstring).
      pan_early_exit: ``True`` (default): the PAN loop is a ``lax.while_loop`` that skips the
        iterations left after the early stop (under ``vmap``: once the whole batch has; NRMP's
        stages are a ``lax.while_loop`` either way, differentiated implicitly, see
        ``NRMPConfig.stage_loop``); ``False``: a fixed ``iter_num``-step loop whose
        stopped iterations are masked out (the same result, always the full cost), which
        reverse-mode differentiation needs (:mod:`mfneupan_jax.sim.mjx_env` tunes through it).
      arrive_threshold: arrival distance to the route end (m).
      arrive_progress_margin: arrival also needs the progress within this arc length of the end.
      path_interval: route sampling interval (m).
      path_max_points: static number of route samples (a longer route is an error).
      path_window: samples searched ahead of the progress for the nearest path point.
      ref_decel: deceleration (m/s^2) of the ``v_ref`` ramp at the route end.
      approach_radius: remaining arc length (m) below which reference headings point at the end.
      collision_threshold: clearance (m) below which the escape policy runs.
      escape_speed: speed cap (m/s) while in danger.
      v_filter: low-pass coefficient ``a`` on ``v`` in ``[0, 1)``; 0 disables.
      w_clip: ``|w|`` clip of the output (rad/s).
      nrmp_*: solver options of :class:`mfneupan_jax.nrmp.NRMPConfig` (same defaults).
      guard_horizon: steps ``K`` of the guard's look-ahead (0 disables it; ``<= receding``).
      guard_threshold: look-ahead score (m) below which the guard replaces the plan.
      guard_speeds: speeds (m/s) of the guard's constant controls, besides
        ``-max_reverse_speed``; within ``[-max_speed[0], speed_limit]``.
      guard_turns: number of turn rates, evenly spaced in ``[-w_clip, w_clip]``.
      guard_slack: allowance (m/s) added to the clearance per second of look-ahead (later steps
        are replanned before they happen).
      guard_unseen_speed: ``v_u`` (m/s), the speed bound of movers the sensor has not seen; ``> 0``
        (with the guard on) makes the guard rank its candidates by the *unseen margin* as well
        ("Stop / escape policy": space outside the field of view of the last
        ``guard_unseen_frames`` frames may hold a mover). 0 disables it.
      guard_unseen_frames: past sensor poses remembered for the unseen margin.
      guard_unseen_fov_half_angle, guard_unseen_fov_range: the sensor's field of view (rad, m).
      guard_unseen_sensor: ``(x, y, yaw)`` sensor mount in the robot frame. (``MfNeuPAN`` sets
        these three from its perception config.)
      guard_unseen_trigger: also trigger the guard when the executed plan reverses (``v < 0`` at
        some step) into space with a negative unseen margin.
      guard_calm_reverse: with no valid point faster than ``stall_break_static_speed`` within
        ``stall_break_radius`` (a *calm* scene), the guard's candidates follow the reverse-heading
        rule: none reverses while the heading is more than ``reverse_heading_limit`` off the
        route's (outside the final approach). Backing away from a mover stays allowed.
      guard_calm_reverse_speed: in a calm scene the guard's candidates reverse no faster than
        this (m/s); ``None``: no cap (their grid's speeds).
      stall_break_time: seconds at the stall counter's cap before a stall break (0 disables it;
        needs the guard); see "Stall policy" in :mod:`mfneupan_jax.policies`.
      stall_break_steps: steps a stall break lasts.
      stall_break_rank: how the break ranks the guard's safe candidates that move:
        ``"clearance"`` (default) the largest look-ahead score, ``"reference"`` the end nearest
        the (shifted) reference at step ``guard_horizon``, as the guard itself ranks them.
      stall_break_clearance: the look-ahead score a break's candidate must keep (m); ``None``:
        ``guard_threshold``.
      stall_break_radius, stall_break_static_speed: a valid point faster than the speed (m/s)
        within the radius (m) of the robot prevents or ends a break.
      heading_sensitivity: also pass NRMP ``lam_th = d(estimate)/d(th)`` (when its problem has
        that field), so the obstacle rows see that turning moves the robot's edges; without it an
        obstacle within the span of the flat front is a local minimum (see module docstring).
      heading_sensitivity_stalled: with ``heading_sensitivity`` off, pass ``lam_th`` only on steps
        the stall policy counts as stalled (``stall_time`` or longer below ``stall_speed``): the
        rows' heading term frees a robot parked in front of a flat obstacle, but while moving it
        makes the paths longer (``docs/paper_tables.md``, "Where the path length comes from").
      reroute_cells: ``n > 0`` turns on the grid re-route (:mod:`mfneupan_jax.reroute`; 0, off,
        by default): with static points on the route within ``reroute_lookahead`` m ahead, the
        reference follows a shortest path round them on an ``n x n`` grid of ``reroute_cell``
        m cells centred on the robot. A cell within ``max(h) + reroute_clearance`` of a point
        slower than ``reroute_speed`` (m/s) is blocked; its cost rises by up to
        ``reroute_margin_cost`` over ``reroute_margin`` m outside that; cells along the last
        step's re-route cost ``reroute_keep`` (in ``(0, 1]``) times as much.
      stall_policy: ``False`` turns the stall policy (restarts, margin relaxation, detour,
        line-of-sight headings) off: the reference has none.
      stop_policy: without the guard, what happens in danger: ``"escape"`` (default, the escape
        candidates of "Stop / escape policy" in :mod:`mfneupan_jax.policies`) or ``"stop"``, the reference's rule: command
        exactly ``[0, 0]`` while the current clearance is below ``collision_threshold``.
    """

    receding: int = 10
    step_time: float = 0.1
    ref_speed: float = 4.0
    max_speed: tuple[float, float] = (8.0, 3.0)
    max_reverse_speed: float = 0.3
    reverse_heading_limit: float = math.pi
    max_accel: tuple[float, float] = (8.0, 3.0)
    limit_first_accel: bool = True
    dune_max_num: int = 100
    nrmp_max_num: int = 10
    dune_candidate_factor: int = 0
    max_input_points: int = 512
    iter_num: int = 2
    iter_threshold: float = 0.1
    pan_early_exit: bool = True
    arrive_threshold: float = 0.1
    arrive_progress_margin: float = 1.0
    path_interval: float = 0.1
    path_max_points: int = 4096
    path_window: int = 40
    ref_decel: float = 2.0
    approach_radius: float = 1.0
    collision_threshold: float = 0.1
    escape_speed: float = 0.5
    v_filter: float = 0.0
    w_clip: float = 3.0
    # NRMP solver options: defaults are NRMPConfig's own (see _NRMP_DEFAULT).
    nrmp_iterations: int = _NRMP_DEFAULT.iterations
    nrmp_stages: int = _NRMP_DEFAULT.stages
    nrmp_rho: float = _NRMP_DEFAULT.rho
    nrmp_rho_hinge_factor: float = _NRMP_DEFAULT.rho_hinge_factor
    nrmp_sigma: float = _NRMP_DEFAULT.sigma
    nrmp_alpha: float = _NRMP_DEFAULT.alpha
    nrmp_scaling_iters: int = _NRMP_DEFAULT.scaling_iters
    nrmp_polish_steps: int = getattr(_NRMP_DEFAULT, "polish_steps", 0)
    nrmp_early_exit: bool = _NRMP_DEFAULT.early_exit
    heading_sensitivity: bool = True
    heading_sensitivity_stalled: bool = False
    ref_speed_margin: float | None = 1.0
    stall_speed: float = 0.2
    stall_time: float = 1.0
    stall_relax_time: float = 2.0
    stall_d_max: float = 0.3
    stall_q_gain: float = 2.5
    detour_max_offset: float = 3.0
    detour_step: float = 0.25
    detour_clearance: float = 0.3
    los_lookahead: float = 2.0
    reroute_cells: int = 0
    reroute_cell: float = 0.35
    reroute_lookahead: float = 10.0
    reroute_clearance: float = 0.3
    reroute_margin: float = 1.0
    reroute_margin_cost: float = 4.0
    reroute_speed: float = 0.3
    reroute_keep: float = 0.5
    guard_horizon: int = 0
    guard_threshold: float = 0.2
    guard_speeds: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0)
    guard_turns: int = 5
    guard_slack: float = 0.1
    guard_unseen_speed: float = 0.0
    guard_unseen_frames: int = 20
    guard_unseen_fov_half_angle: float = math.pi / 2
    guard_unseen_fov_range: float = 10.0
    guard_unseen_sensor: tuple[float, float, float] = (0.0, 0.0, 0.0)
    guard_unseen_trigger: bool = False
    guard_calm_reverse: bool = False
    guard_calm_reverse_speed: float | None = None
    stall_break_time: float = 0.0
    stall_break_steps: int = 10
    stall_break_rank: str = "clearance"
    stall_break_clearance: float | None = None
    stall_break_radius: float = 5.0
    stall_break_static_speed: float = 0.3
    stall_policy: bool = True
    stop_policy: str = "escape"

    def __post_init__(self):
        if self.receding < 1 or self.step_time <= 0:
            raise ValueError("receding must be >= 1 and step_time > 0")
        if self.max_reverse_speed < 0 or min(self.max_speed) <= 0 or min(self.max_accel) <= 0:
            raise ValueError("max_speed and max_accel must be positive, max_reverse_speed >= 0")
        if not 0 <= self.reverse_heading_limit <= math.pi:
            raise ValueError(f"reverse_heading_limit must lie in [0, pi], got {self.reverse_heading_limit}")
        if self.dune_max_num < 1 or self.nrmp_max_num < 1 or self.max_input_points < 1:
            raise ValueError("dune_max_num, nrmp_max_num and max_input_points must be >= 1")
        if self.nrmp_max_num > self.dune_max_num:
            raise ValueError("nrmp_max_num must not exceed dune_max_num")
        if self.dune_candidate_factor < 0:
            raise ValueError(f"dune_candidate_factor must be >= 0, got {self.dune_candidate_factor}")
        if self.iter_num < 1:
            raise ValueError(f"iter_num must be >= 1, got {self.iter_num}")
        if not 0.0 <= self.v_filter < 1.0:
            raise ValueError(f"v_filter must lie in [0, 1), got {self.v_filter}")
        if self.path_window < 1 or self.path_max_points < 2 or self.path_interval <= 0:
            raise ValueError("path_window >= 1, path_max_points >= 2 and path_interval > 0 needed")
        if self.ref_speed < 0 or self.ref_decel <= 0 or self.escape_speed < 0 or self.w_clip < 0:
            raise ValueError("ref_speed, escape_speed, w_clip must be >= 0 and ref_decel > 0")
        if self.ref_speed_margin is not None and self.ref_speed_margin < 0:
            raise ValueError(f"ref_speed_margin must be >= 0 or None, got {self.ref_speed_margin}")
        if self.stall_speed < 0 or self.stall_time < 0 or self.stall_relax_time <= 0:
            raise ValueError("stall_speed, stall_time must be >= 0 and stall_relax_time > 0")
        if self.heading_sensitivity_stalled and not self.stall_policy:
            raise ValueError("heading_sensitivity_stalled needs the stall policy (stall_policy: true)")
        if self.stop_policy not in ("escape", "stop"):
            raise ValueError(f"stop_policy must be 'escape' or 'stop', got {self.stop_policy!r}")
        if self.detour_max_offset < 0 or self.detour_step <= 0 or self.detour_clearance < 0:
            raise ValueError("detour_max_offset, detour_clearance must be >= 0, detour_step > 0")
        if self.reroute_cells < 0 or (self.reroute_cells and self.reroute_cells < 8):
            raise ValueError(f"reroute_cells must be 0 (off) or >= 8, got {self.reroute_cells}")
        if (self.reroute_cell <= 0 or self.reroute_lookahead <= 0 or self.reroute_clearance < 0
                or self.reroute_margin < 0 or self.reroute_margin_cost < 0 or self.reroute_speed < 0
                or not 0 < self.reroute_keep <= 1):
            raise ValueError("reroute_cell, reroute_lookahead must be > 0; reroute_clearance, "
                             "reroute_margin, reroute_margin_cost, reroute_speed >= 0; "
                             "reroute_keep in (0, 1]")
        if self.los_lookahead <= 0:
            raise ValueError(f"los_lookahead must be > 0, got {self.los_lookahead}")
        if self.stall_d_max < 0:
            raise ValueError(f"stall_d_max must be >= 0, got {self.stall_d_max}")
        if not 0 <= self.guard_horizon <= self.receding:
            raise ValueError(f"guard_horizon must lie in [0, receding], got {self.guard_horizon}")
        if self.guard_horizon and (self.guard_turns < 1 or self.guard_threshold < 0
                                   or self.guard_slack < 0 or not self.guard_speeds):
            raise ValueError("guard: guard_turns >= 1, guard_threshold, guard_slack >= 0 and "
                             "at least one guard speed needed")
        if self.guard_horizon and any(
            not -self.max_speed[0] <= v <= self.speed_limit for v in self.guard_speeds
        ):
            raise ValueError("guard_speeds must lie in [-max_speed[0], speed limit]")
        if self.guard_unseen_speed < 0 or self.guard_unseen_frames < 1:
            raise ValueError("guard_unseen_speed must be >= 0 and guard_unseen_frames >= 1")
        if self.guard_unseen_speed > 0 and not self.guard_horizon:
            raise ValueError("guard_unseen_speed > 0 acts through the guard: set guard_horizon > 0")
        if self.guard_unseen_fov_half_angle <= 0 or self.guard_unseen_fov_range <= 0:
            raise ValueError("guard_unseen_fov_half_angle and guard_unseen_fov_range must be > 0")
        if self.guard_calm_reverse_speed is not None and self.guard_calm_reverse_speed < 0:
            raise ValueError(f"guard_calm_reverse_speed must be >= 0 or None, got "
                             f"{self.guard_calm_reverse_speed}")
        if self.stall_break_time < 0 or self.stall_break_steps < 1 or self.stall_break_radius < 0:
            raise ValueError("stall_break_time, stall_break_radius must be >= 0 and "
                             "stall_break_steps >= 1")
        if self.stall_break_rank not in ("clearance", "reference"):
            raise ValueError(f"stall_break_rank must be 'clearance' or 'reference', got "
                             f"{self.stall_break_rank!r}")
        if self.stall_break_clearance is not None and self.stall_break_clearance < 0:
            raise ValueError(f"stall_break_clearance must be >= 0 or None, got {self.stall_break_clearance}")
        if self.stall_break_time > 0 and not self.guard_horizon:
            raise ValueError("stall_break_time > 0 acts through the guard: set guard_horizon > 0")
        if len(self.guard_unseen_sensor) != 3:
            raise ValueError("guard_unseen_sensor must be (x, y, yaw)")
        self.nrmp_config  # validates the solver options

    @property
    def speed_limit(self) -> float:
        """Upper bound of ``v`` planned and executed: ``min(max_speed[0], ref_speed + margin)``."""
        if self.ref_speed_margin is None:
            return float(self.max_speed[0])
        return float(min(self.max_speed[0], self.ref_speed + self.ref_speed_margin))

    @property
    def nrmp_config(self) -> nrmp_lib.NRMPConfig:
        return nrmp_lib.NRMPConfig(
            horizon=self.receding,
            dt=self.step_time,
            max_points=self.nrmp_max_num,
            u_min=(-float(self.max_reverse_speed), -float(self.max_speed[1])),
            u_max=(self.speed_limit, float(self.max_speed[1])),
            a_max=(float(self.max_accel[0]), float(self.max_accel[1])),
            first_rate=bool(self.limit_first_accel),
            # The NRMP stages stop at the exit (under vmap: once the batch has), and reverse mode
            # differentiates the accepted KKT point implicitly (nrmp.solve)
            stage_loop="while",
            **{
                name: getattr(self, "nrmp_" + name)
                for name in _NRMP_SOLVER_OPTIONS
                if name in _NRMP_FIELDS
            },
        )
