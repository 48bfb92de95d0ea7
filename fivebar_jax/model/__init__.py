"""The robot: parameters, closed-form kinematics and dynamics, friction (NumPy or JAX arrays)."""
