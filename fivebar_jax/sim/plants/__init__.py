"""Plants the rollout drives: analytic (JAX), MJX, MuJoCo C; MJCF generation."""
