"""Tests run in float64 unless a test asks for float32 explicitly; several CPU devices are
forced so that the sharded code paths run on this machine too. JAX's persistent compilation
cache (the commands' too) is a fresh folder per test session, shared by the xdist workers:
cold as in CI, never the user's, and a program that several tests compile alike compiles once."""

import atexit
import os
import shutil
import tempfile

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
