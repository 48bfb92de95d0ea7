"""Tests run in float64 unless a test asks for float32 explicitly; several CPU devices are
forced so that the sharded code paths run on this machine too. JAX's persistent compilation
cache (the commands' too) is a fresh folder per test session, shared by the xdist workers:
cold as in CI, never the user's, and a program that several tests compile alike compiles once."""

import atexit
import fcntl
import os
import pathlib
import shutil
import tempfile

import pytest

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4")
# The tests compile far more than they run: LLVM at -O0 takes about a fifth off their CPU time
# (measured on test_kinematics + test_rollout and on a test_fused gradient test); XLA's own
# passes still run and neither level uses fast math.
if "xla_backend_optimization_level" not in os.environ["XLA_FLAGS"]:
    os.environ["XLA_FLAGS"] += " --xla_backend_optimization_level=0"
os.environ.setdefault("MPLBACKEND", "Agg")
if "FIVEBAR_TEST_CACHE" not in os.environ:
    os.environ["FIVEBAR_TEST_CACHE"] = os.environ["XDG_CACHE_HOME"] = tempfile.mkdtemp(
        prefix="fivebar-test-cache-")
    atexit.register(shutil.rmtree, os.environ["FIVEBAR_TEST_CACHE"], True)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", os.path.join(os.environ["FIVEBAR_TEST_CACHE"],
                                                            "fivebar-jax", "jax"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


@pytest.fixture(scope="session")
def release_runtime():
    """(build folder, path of fivebar-rt): the C runtime's Release build with CMake, made once
    per test session in the session's cache folder and shared by the xdist workers (the first
    builds under a file lock, the others then find it up to date) for every test that runs
    the default runtime. Tests only read it: their outputs go to their own tmp_path."""
    from fivebar_jax.export import runner

    d = os.path.join(os.environ["FIVEBAR_TEST_CACHE"], "rt-release")
    os.makedirs(d, exist_ok=True)
    with open(d + ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        rt = runner.build_runtime(d)
    return pathlib.Path(d).resolve(), rt


@pytest.fixture
def params_doc():
    """The virtual robot's params as a params JSON document (a dict)."""
    from fivebar_jax.io.params_json import params_to_dict
    from fivebar_jax.model.params import FiveBarParams

    return params_to_dict(FiveBarParams.virtual_robot())


@pytest.fixture
def gains_doc():
    """The paper's hardware gains with the default controller, as a gains JSON document."""
    from fivebar_jax.control.ctc import ControllerConfig, Gains

    return {**Gains.paper_hardware().to_dict(), "controller": ControllerConfig().to_dict()}
