"""Test-wide settings: one XLA/BLAS thread (stable timings, no oversubscription) and strict numerics."""

import os
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault(
    "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
)
os.environ.setdefault("WANDB_MODE", "disabled")
# One persistent compilation cache for the test run: xdist workers, the entry points the tests
# start and the notebook kernels compile the same programs, and load them from here instead.
_CACHE = os.path.join(tempfile.gettempdir(), f"mfneupan_jax_test_xla_{os.getuid()}")
os.environ.setdefault("MFNEUPAN_JAX_CACHE", _CACHE)
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.environ["MFNEUPAN_JAX_CACHE"])
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")

# The files whose tests take longest (cold cache, 2 cores), longest first. `--dist loadfile`
# hands whole files to the workers in collection order as they free up; with the long files
# first the short ones fill in at the end (in name order the longest, test_tuning.py, came last
# but one).
_LONG_FILES = ("test_tuning.py", "test_perception.py", "test_planner.py", "test_nrmp.py",
               "test_mjx_env.py", "test_multiframe.py", "test_notebooks.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_LONG_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(_LONG_FILES)))  # stable
