"""Tests run in float64 unless a test asks for float32 explicitly; several CPU devices are
forced so that the sharded code paths run on this machine too."""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4")
os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
