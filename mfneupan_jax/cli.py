"""Helpers for the command-line entry points in ``train/`` and ``eval/`` (no hydra here).

* :func:`setup` quiets start-up noise (JAX's "no TPU" notice, MJX's warp import messages) and
  turns on JAX's persistent compilation cache, so that a second run of an entry point reuses the
  programs the first one compiled instead of compiling them again.
* :func:`user_errors` turns configuration and input errors into one line on stderr and exit
  status 2 (``HYDRA_FULL_ERROR=1`` shows the traceback instead).
"""

from __future__ import annotations

import functools
import logging
import os
import pathlib
import re
import sys

__all__ = ["setup", "cache_dir", "host_device_pool", "host_devices_per_core", "user_errors", "number",
           "UserError"]

log = logging.getLogger(__name__)


class UserError(ValueError):
    """A bad command-line value (the message names the key)."""


def cache_dir() -> pathlib.Path | None:
    """Where compiled programs are cached: ``$MFNEUPAN_JAX_CACHE`` (empty or ``off``: no cache),
    else ``$XDG_CACHE_HOME/mfneupan_jax/xla`` (``~/.cache/mfneupan_jax/xla``)."""
    env = os.environ.get("MFNEUPAN_JAX_CACHE")
    if env is not None:
        return None if env.strip().lower() in ("", "off", "0", "none") else pathlib.Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
    return pathlib.Path(base) / "mfneupan_jax" / "xla"


def host_device_pool() -> None:
    """Gives XLA's CPU intra-op pool more threads than the forced host devices (``NPROC``, the
    pool's size, unless it is set).

    Each host device's program (``--xla_force_host_platform_device_count``) runs on a thread of
    that pool, one thread per core by default, and batched LAPACK calls (NRMP's Cholesky) wait
    there for sub-tasks queued on the same pool: with as many devices as cores every thread waits
    and the run stalls (docs/batch_engine.md). Call it before the first JAX computation (XLA reads
    ``XLA_FLAGS`` and ``NPROC`` when it starts its CPU client, not at import).
    """
    m = re.search(r"xla_force_host_platform_device_count=(\d+)", os.environ.get("XLA_FLAGS", ""))
    if m and int(m.group(1)) > 1:
        os.environ.setdefault("NPROC", str((os.cpu_count() or 1) + int(m.group(1))))


def host_devices_per_core() -> None:
    """One XLA host CPU device per core (``MFNEUPAN_SHARD_DEVICES=N``: ``N``), each on one
    thread, unless ``XLA_FLAGS`` is set already; then :func:`host_device_pool`. For the entry
    points that shard over local devices (hosts with GPUs use those). Call it before the first
    JAX computation."""
    if "XLA_FLAGS" not in os.environ:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        n = int(os.environ.get("MFNEUPAN_SHARD_DEVICES", cores))
        os.environ["XLA_FLAGS"] = ((f"--xla_force_host_platform_device_count={n} " if n > 1 else "")
                                   + "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
    host_device_pool()


def setup(compilation_cache: bool = True) -> pathlib.Path | None:
    """Quiets start-up log noise and enables the persistent compilation cache (see module doc).

    Returns the cache directory in use (``None``: off).
    """
    logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)  # "Unable to init TPU"
    import jax  # noqa: PLC0415 - after the entry point set XLA_FLAGS

    path = cache_dir() if compilation_cache else None
    if path is not None:
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as e:  # a read-only home: run without the cache
            log.warning("compilation cache off (%s: %s)", path, e)
            return None
        jax.config.update("jax_compilation_cache_dir", str(path))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


def user_errors(fn):
    """Decorator for an entry point's ``main``: ``ValueError`` / ``KeyError`` /
    ``FileNotFoundError`` (the library's config and input errors) end the program with one line
    ``error: <message>`` and exit status 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (ValueError, KeyError, FileNotFoundError) as e:
            if os.environ.get("HYDRA_FULL_ERROR") == "1":
                raise
            msg = e.args[0] if isinstance(e, KeyError) and e.args else e
            print(f"error: {msg}", file=sys.stderr)
            sys.exit(2)

    return wrapper


def number(cfg, key: str, *, integer: bool = False, minimum: float | None = None,
           positive: bool = False):
    """``cfg[key]`` (dotted keys reach into nested mappings) checked to be a number
    (``integer``: a whole one) of at least ``minimum`` (``positive``: above 0).

    Raises:
      UserError: naming the key, e.g. ``episodes=-1: expected an integer >= 1``.
    """
    value = cfg
    for part in key.split("."):
        value = value[part]
    kind = "an integer" if integer else "a number"
    bound = f" >= {minimum:g}" if minimum is not None else (" > 0" if positive else "")
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if ok and integer:
        ok = float(value).is_integer()
    if ok and minimum is not None:
        ok = value >= minimum
    if ok and positive:
        ok = value > 0
    if not ok:
        raise UserError(f"{key}={value!r}: expected {kind}{bound}")
    return int(value) if integer else float(value)
