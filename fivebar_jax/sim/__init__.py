"""Closed-loop simulation: plants, the general rollout and the fused batched kernel."""
