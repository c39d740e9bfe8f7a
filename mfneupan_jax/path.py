"""Reference path: waypoints -> a padded, uniformly sampled route, and the jittable reference.

Notation
--------
Frame: everything here is in the *world frame*. A pose or path state is ``[x, y, th]``.

Route. Waypoints ``(M, 3)`` are joined either by straight lines (``curve_style="line"``; the
heading of a sample is its segment's direction, the waypoint headings are ignored) or by the
shortest Dubins curve between consecutive poses (``"dubins"``, turning radius ``r``). A Dubins
curve is one of the six words ``LSL, RSR, LSR, RSL, RLR, LRL`` (``L``/``R`` an arc of radius ``r``
to the left/right, ``S`` a straight segment); for each word the three segment lengths follow in
closed form from the normalized geometry (Shkel & Lumelsky 2001; distance ``d = D / r`` between
the poses, headings ``a, b`` relative to the chord), and the shortest feasible word is kept.

Sampling. The route of arc length ``L`` is sampled at ``s_i = i * interval`` for
``i = 0..n-2`` and ``s_{n-1} = L`` (the end point is always a sample). The samples go into a
fixed-size :class:`RefPath` of ``max_points`` rows (padding repeats the end point, ``mask``
marks real rows); headings are unwrapped so they can be interpolated linearly.

Reference (jittable, :func:`reference`). Progress is a continuous arc length ``sigma``. Each
control step projects the robot position onto the path segments inside a window of ``window``
samples starting at the previous progress (so routes that loop or cross themselves are followed
in order) and keeps ``sigma = max(previous, projection)``. The ``T+1`` reference states sit at
``sigma_k = min(sigma + k * ref_speed * dt, L)``, ``k = 0..T``, and the reference speeds are

    v_ref_k = min(ref_speed, sqrt(2 * ref_decel * (L - sigma_k))),   k = 0..T-1,

which ramp to 0 at the route end. In the *final approach* (remaining arc ``L - sigma <=
approach_radius``) the reference headings are replaced by the bearing from the robot to the end
point (or that bearing + pi, whichever is closer to the robot heading), and with bearing + pi (the
end behind the robot) the reference speeds change sign: the route end then stays reachable for a
differential drive with a lateral offset or one that overshot it, instead of a local minimum that
parks the robot next to the goal (a forward speed reference with the end behind held the robot
0.9 m short of it). Reference headings are shifted by a multiple of ``2 pi`` so that
``s_ref_0`` lies within ``pi`` of the robot heading.

Arrival (:func:`arrived`): the robot is within ``threshold`` of the end point and its progress is
within ``margin`` metres of arc length of the end.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "RefPath",
    "Reference",
    "dubins_words",
    "dubins_shortest",
    "make_path",
    "route_length",
    "project",
    "reference",
    "arrived",
    "path_states",
]

_TWO_PI = 2.0 * math.pi


class RefPath(NamedTuple):
    """A sampled route, padded to a static size (a pytree).

    Attributes:
      points: ``(P, 3)`` samples ``[x, y, th]`` (``th`` unwrapped); rows ``>= num`` repeat the end.
      mask: ``(P,)`` True for real samples.
      num: ``()`` int32, number of real samples (``>= 2``).
      length: ``()`` route arc length ``L`` in metres.
      interval: ``()`` sampling interval in metres.
    """

    points: jax.Array
    mask: jax.Array
    num: jax.Array
    length: jax.Array
    interval: jax.Array


class Reference(NamedTuple):
    """Output of :func:`reference`.

    Attributes:
      s_ref: ``(T+1, 3)`` reference states.
      v_ref: ``(T,)`` reference speeds.
      progress: ``()`` new progress ``sigma`` (arc length).
      remaining: ``()`` remaining arc length ``L - sigma``.
      dist_to_end: ``()`` Euclidean distance from the robot to the route end.
      lateral: ``()`` distance from the robot to its projection on the path.
    """

    s_ref: jax.Array
    v_ref: jax.Array
    progress: jax.Array
    remaining: jax.Array
    dist_to_end: jax.Array
    lateral: jax.Array


# --------------------------------------------------------------------------------------------
# Dubins curves (numpy, float64: path construction happens once, outside jit)
# --------------------------------------------------------------------------------------------


def _mod2pi(a):
    return a - _TWO_PI * math.floor(a / _TWO_PI)


def _advance(pose, kind: str, length: float, radius: float):
    """Pose after driving ``length`` metres of primitive ``kind`` (``L``, ``R`` or ``S``)."""
    x, y, th = pose
    if kind == "S":
        return (x + length * math.cos(th), y + length * math.sin(th), th)
    phi = length / radius
    if kind == "L":
        return (
            x + radius * (math.sin(th + phi) - math.sin(th)),
            y + radius * (math.cos(th) - math.cos(th + phi)),
            th + phi,
        )
    return (
        x + radius * (math.sin(th) - math.sin(th - phi)),
        y + radius * (math.cos(th - phi) - math.cos(th)),
        th - phi,
    )


def dubins_words(start, goal, radius: float) -> dict[str, tuple[float, float, float]]:
    """Normalized segment lengths ``(t, p, q)`` of every feasible Dubins word.

    Lengths are in units of ``radius`` (arc lengths are angles); the metric length of a word is
    ``radius * (t + p + q)``. Infeasible words are absent.
    """
    x0, y0, th0 = (float(v) for v in start)
    x1, y1, th1 = (float(v) for v in goal)
    dx, dy = (x1 - x0) / radius, (y1 - y0) / radius
    d = math.hypot(dx, dy)
    chord = math.atan2(dy, dx) if d > 0 else 0.0
    a = _mod2pi(th0 - chord)
    b = _mod2pi(th1 - chord)
    sa, ca, sb, cb = math.sin(a), math.cos(a), math.sin(b), math.cos(b)
    cab = math.cos(a - b)
    words: dict[str, tuple[float, float, float]] = {}

    p2 = 2.0 + d * d - 2.0 * cab + 2.0 * d * (sa - sb)
    if p2 >= 0.0:
        tmp = math.atan2(cb - ca, d + sa - sb)
        words["LSL"] = (_mod2pi(tmp - a), math.sqrt(p2), _mod2pi(b - tmp))
    p2 = 2.0 + d * d - 2.0 * cab + 2.0 * d * (sb - sa)
    if p2 >= 0.0:
        tmp = math.atan2(ca - cb, d - sa + sb)
        words["RSR"] = (_mod2pi(a - tmp), math.sqrt(p2), _mod2pi(tmp - b))
    p2 = -2.0 + d * d + 2.0 * cab + 2.0 * d * (sa + sb)
    if p2 >= 0.0:
        p = math.sqrt(p2)
        tmp = math.atan2(-ca - cb, d + sa + sb) - math.atan2(-2.0, p)
        words["LSR"] = (_mod2pi(tmp - a), p, _mod2pi(tmp - b))
    p2 = -2.0 + d * d + 2.0 * cab - 2.0 * d * (sa + sb)
    if p2 >= 0.0:
        p = math.sqrt(p2)
        tmp = math.atan2(ca + cb, d - sa - sb) - math.atan2(2.0, p)
        words["RSL"] = (_mod2pi(a - tmp), p, _mod2pi(b - tmp))
    c = (6.0 - d * d + 2.0 * cab + 2.0 * d * (sa - sb)) / 8.0
    if abs(c) <= 1.0:
        p = _mod2pi(_TWO_PI - math.acos(c))
        t = _mod2pi(a - math.atan2(ca - cb, d - sa + sb) + 0.5 * p)
        words["RLR"] = (t, p, _mod2pi(a - b - t + p))
    c = (6.0 - d * d + 2.0 * cab + 2.0 * d * (sb - sa)) / 8.0
    if abs(c) <= 1.0:
        p = _mod2pi(_TWO_PI - math.acos(c))
        t = _mod2pi(-a - math.atan2(ca - cb, d + sa - sb) + 0.5 * p)
        words["LRL"] = (t, p, _mod2pi(b - a - t + p))

    # Keep only words that really end at the goal (guards against round-off at the
    # feasibility boundaries).
    ok = {}
    for word, lengths in words.items():
        pose = (x0, y0, th0)
        for kind, seg in zip(word, lengths):
            pose = _advance(pose, kind, seg * radius, radius)
        err_pos = math.hypot(pose[0] - x1, pose[1] - y1)
        err_th = abs(math.remainder(pose[2] - th1, _TWO_PI))
        if err_pos <= 1e-6 * max(1.0, radius, d * radius) and err_th <= 1e-6:
            ok[word] = lengths
    return ok


def dubins_shortest(start, goal, radius: float) -> tuple[str, tuple[float, float, float], float]:
    """The shortest Dubins word: ``(word, normalized lengths (t, p, q), metric length)``."""
    if not radius > 0:
        raise ValueError(f"min_radius must be positive, got {radius}")
    words = dubins_words(start, goal, radius)
    if not words:  # cannot happen for finite input (some word always exists)
        raise ValueError(f"no Dubins path from {start} to {goal} with radius {radius}")
    word = min(words, key=lambda w: sum(words[w]))
    return word, words[word], radius * sum(words[word])


# --------------------------------------------------------------------------------------------
# Route construction
# --------------------------------------------------------------------------------------------


def _primitives(waypoints: np.ndarray, curve_style: str, min_radius: float):
    """List of ``(kind, length, start_pose, radius)`` primitives that make up the route."""
    prims = []
    for w0, w1 in zip(waypoints[:-1], waypoints[1:]):
        if curve_style == "line":
            seg = float(np.hypot(*(w1[:2] - w0[:2])))
            if seg < 1e-9:
                continue
            th = math.atan2(w1[1] - w0[1], w1[0] - w0[0])
            prims.append(("S", seg, (float(w0[0]), float(w0[1]), th), 1.0))
        else:
            same_pos = float(np.hypot(*(w1[:2] - w0[:2]))) < 1e-9
            if same_pos and abs(math.remainder(float(w1[2] - w0[2]), _TWO_PI)) < 1e-9:
                continue
            word, lengths, _ = dubins_shortest(w0, w1, min_radius)
            pose = (float(w0[0]), float(w0[1]), float(w0[2]))
            for kind, seg in zip(word, lengths):
                if seg * min_radius < 1e-9:
                    continue
                prims.append((kind, seg * min_radius, pose, min_radius))
                pose = _advance(pose, kind, seg * min_radius, min_radius)
    return prims


def _sample(prims, s_query: np.ndarray) -> np.ndarray:
    starts = np.concatenate([[0.0], np.cumsum([p[1] for p in prims])])
    out = np.empty((len(s_query), 3))
    j = 0
    for i, s in enumerate(s_query):
        while j < len(prims) - 1 and s > starts[j + 1]:
            j += 1
        kind, length, pose, radius = prims[j]
        out[i] = _advance(pose, kind, min(max(s - starts[j], 0.0), length), radius)
    return out


def route_length(waypoints, curve_style: str = "line", min_radius: float = 4.0) -> float:
    """Arc length of the route through ``waypoints`` (numpy, float64)."""
    wp = _check_waypoints(waypoints, curve_style)
    return float(sum(p[1] for p in _primitives(wp, curve_style, float(min_radius))))


def _check_waypoints(waypoints, curve_style: str, min_count: int = 2) -> np.ndarray:
    wp = np.asarray(waypoints, dtype=np.float64)
    if wp.ndim != 2 or wp.shape[1] not in (2, 3):
        raise ValueError(f"waypoints must have shape (M, 3) (or (M, 2) for lines), got {wp.shape}")
    if not np.all(np.isfinite(wp)):
        raise ValueError("waypoints contain NaN or inf")
    if wp.shape[0] < min_count:
        raise ValueError(f"a route needs at least 2 poses, got {wp.shape[0]} waypoint(s)")
    if curve_style not in ("line", "dubins"):
        raise ValueError(f"curve_style must be 'line' or 'dubins', got {curve_style!r}")
    if wp.shape[1] == 2:
        if curve_style == "dubins":
            raise ValueError("dubins routes need headings: waypoints of shape (M, 3)")
        wp = np.concatenate([wp, np.zeros((wp.shape[0], 1))], axis=1)
    return wp


def make_path(
    waypoints,
    curve_style: str = "line",
    min_radius: float = 4.0,
    interval: float = 0.1,
    max_points: int = 4096,
    start=None,
    dtype=jnp.float32,
) -> RefPath:
    """Builds the padded :class:`RefPath` through ``waypoints`` (numpy; call outside jit).

    Args:
      waypoints: ``(M, 3)`` poses ``[x, y, th]`` (``(M, 2)`` allowed for lines).
      curve_style: ``"line"`` or ``"dubins"``.
      min_radius: Dubins turning radius in metres.
      interval: sampling interval in metres.
      max_points: static number of rows ``P``.
      start: optional pose ``[x, y, th]`` prepended to the waypoints (the robot's start).

    Raises:
      ValueError: bad waypoints or options, a zero-length route, or a route that needs more than
        ``max_points`` samples at this ``interval``.
    """
    if not interval > 0:
        raise ValueError(f"interval must be positive, got {interval}")
    if not min_radius > 0:
        raise ValueError(f"min_radius must be positive, got {min_radius}")
    wp = _check_waypoints(waypoints, curve_style, 1 if start is not None else 2)
    if start is not None:
        st = np.asarray(start, dtype=np.float64).reshape(-1)
        if st.shape != (3,) or not np.all(np.isfinite(st)):
            raise ValueError(f"start must be a finite pose [x, y, th], got {start!r}")
        wp = np.concatenate([st[None], wp], axis=0)
    prims = _primitives(wp, curve_style, float(min_radius))
    if not prims:
        raise ValueError("the route has zero length (all waypoints coincide)")
    length = float(sum(p[1] for p in prims))
    n_int = int(math.floor(length / interval + 1e-9))
    s = np.arange(n_int + 1) * interval
    if length - s[-1] > 1e-6 * interval:
        s = np.append(s, length)
    else:
        s[-1] = length
    if len(s) < 2:
        s = np.array([0.0, length])
    if len(s) > max_points:
        raise ValueError(
            f"the route ({length:.1f} m at interval {interval} m) needs {len(s)} samples, "
            f"more than path_max_points={max_points}; raise path_max_points or the interval"
        )
    pts = _sample(prims, s)
    pts[:, 2] = np.unwrap(pts[:, 2])
    num = len(s)
    padded = np.concatenate([pts, np.repeat(pts[-1:], max_points - num, axis=0)], axis=0)
    mask = np.arange(max_points) < num
    return RefPath(
        points=jnp.asarray(padded, dtype),
        mask=jnp.asarray(mask),
        num=jnp.asarray(num, jnp.int32),
        length=jnp.asarray(length, dtype),
        interval=jnp.asarray(interval, dtype),
    )


# --------------------------------------------------------------------------------------------
# Jittable reference generation
# --------------------------------------------------------------------------------------------


def _interp(path: RefPath, sigma):
    """Path state at arc lengths ``sigma: (k,)`` (clamped to ``[0, L]``) -> ``(k, 3)``."""
    sigma = jnp.clip(sigma, 0.0, path.length)
    last = path.num - 1
    i0 = jnp.clip(jnp.floor(sigma / path.interval).astype(jnp.int32), 0, last - 1)
    s0 = i0.astype(sigma.dtype) * path.interval
    s1 = jnp.where(i0 + 1 >= last, path.length, s0 + path.interval)
    frac = jnp.clip((sigma - s0) / jnp.maximum(s1 - s0, 1e-9), 0.0, 1.0)
    p0 = path.points[i0]
    p1 = path.points[i0 + 1]
    return p0 + frac[:, None] * (p1 - p0)


def project(path: RefPath, position, progress, window: int):
    """Projects ``position: (2,)`` onto the segments ``[i, i+1]`` of a window ahead of progress.

    Returns:
      ``(sigma, lateral)``: arc length of the nearest projection (never below ``progress``) and
      the distance to it.
    """
    last = path.num - 1
    i_start = jnp.clip(jnp.floor(progress / path.interval).astype(jnp.int32), 0, last - 1)
    idx = jnp.clip(i_start + jnp.arange(window, dtype=jnp.int32), 0, last - 1)
    a = path.points[idx, :2]
    b = path.points[idx + 1, :2]
    ab = b - a
    seg2 = jnp.sum(ab * ab, axis=-1)
    t = jnp.clip(jnp.sum((position[None, :] - a) * ab, axis=-1) / jnp.maximum(seg2, 1e-12), 0.0, 1.0)
    closest = a + t[:, None] * ab
    # selection and a reported distance only: not differentiated (the norm has none at 0, on
    # the path)
    dist = jnp.linalg.norm(jax.lax.stop_gradient(position[None, :] - closest), axis=-1)
    j = jnp.argmin(dist)
    s_a = idx[j].astype(progress.dtype) * path.interval
    s_b = jnp.where(idx[j] + 1 >= last, path.length, s_a + path.interval)
    sigma = s_a + t[j] * (s_b - s_a)
    return jnp.maximum(sigma, progress), dist[j]


def reference(
    path: RefPath,
    pose,
    progress,
    horizon: int,
    dt: float,
    ref_speed: float,
    window: int,
    ref_decel: float,
    approach_radius: float,
) -> Reference:
    """Reference states and speeds for the horizon (see the module docstring). Jittable."""
    pose = jnp.asarray(pose)
    dtype = pose.dtype
    progress = jnp.asarray(progress, dtype)
    sigma, lateral = project(path, pose[:2], progress, window)
    k = jnp.arange(horizon + 1, dtype=dtype)
    sig_k = jnp.minimum(sigma + k * (ref_speed * dt), path.length)
    s_ref = _interp(path, sig_k)
    rem_k = jnp.maximum(path.length - sig_k[:-1], 0.0)
    # sqrt(0) has no derivative: the double where keeps the value and gives the end a zero one
    pos = rem_k > 0
    ramp = jnp.where(pos, jnp.sqrt(2.0 * ref_decel * jnp.where(pos, rem_k, 1.0)), 0.0)
    v_ref = jnp.minimum(ref_speed, ramp)

    end = path.points[path.num - 1]
    delta = end[:2] - pose[:2]
    dist_to_end = jnp.linalg.norm(delta)
    remaining = path.length - sigma
    bearing = jnp.arctan2(delta[1], delta[0])
    fwd = pose[2] + jnp.remainder(bearing - pose[2] + jnp.pi, 2 * jnp.pi) - jnp.pi
    back = pose[2] + jnp.remainder(bearing + jnp.pi - pose[2] + jnp.pi, 2 * jnp.pi) - jnp.pi
    ahead = jnp.abs(fwd - pose[2]) <= jnp.abs(back - pose[2])
    approach_heading = jnp.where(ahead, fwd, back)
    final = (remaining <= approach_radius) & (dist_to_end > 1e-3)
    # With the end behind the robot the approach is in reverse: the speed reference too.
    v_ref = jnp.where(final & ~ahead, -v_ref, v_ref)
    th = s_ref[:, 2]
    th = th + 2 * jnp.pi * jnp.round((pose[2] - th[0]) / (2 * jnp.pi))
    th = jnp.where(final, jnp.broadcast_to(approach_heading, th.shape), th)
    s_ref = jnp.concatenate([s_ref[:, :2], th[:, None]], axis=1)
    return Reference(
        s_ref=s_ref,
        v_ref=v_ref,
        progress=sigma,
        remaining=remaining,
        dist_to_end=dist_to_end,
        lateral=lateral,
    )


def arrived(path: RefPath, pose, progress, threshold: float, margin: float):
    """True when ``pose`` is within ``threshold`` of the route end and progress is near the end."""
    end = path.points[path.num - 1]
    near = jnp.linalg.norm(end[:2] - pose[:2]) <= threshold
    return near & (path.length - progress <= margin)


def path_states(path: RefPath) -> np.ndarray:
    """The real samples ``(num, 3)`` as numpy (for plotting and logging)."""
    return np.asarray(path.points)[: int(path.num)]
