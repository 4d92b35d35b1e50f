"""Shared fixtures: float64 where a test compares against analytic values or an oracle.

One persistent XLA compilation cache serves the whole test run, in this
process and in every process a test starts (the emulated Due, the CLI, PIL's
models, Dask workers inherit it through the environment): the closed loop is
compiled once per shape and option set instead of once per process.  The
cache lives in a temporary folder removed at the end, so no run sees another
run's executables; a JAX_COMPILATION_CACHE_DIR set by the caller is used as
it is and kept.
"""

import os
import shutil
import tempfile

import jax
import pytest

import jaxauv

_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="jaxauv-test-xla-cache-")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")  # small programs compile faster
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


# The longest modules first: with two workers taking whole modules (-n 2 --dist loadfile), none of
# them may start last and leave one core idle while it runs.
HEAVY_FIRST = ("test_tune.py", "test_robustness.py", "test_files.py", "test_firmware.py", "test_simulate.py",
               "test_sensors_loop.py", "test_hil_lockstep.py", "test_imu.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: a module's own order is kept


def pytest_sessionfinish(session, exitstatus):
    if _OWN_CACHE:
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


@pytest.fixture
def vehicle64(x64):
    return jaxauv.paper_vehicle()


@pytest.fixture(scope="session")
def vehicle32():
    return jaxauv.paper_vehicle()
