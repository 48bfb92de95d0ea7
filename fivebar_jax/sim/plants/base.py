"""The plant interface the closed-loop rollout drives.

A plant is a pytree with three pure methods:

    state = plant.init(theta0, omega0)            # actuated angles/rates (2,) -> plant state
    state = plant.step(state, tau, dt)            # one control tick under constant torque tau
    theta, omega = plant.observe(state)           # true actuated angles and rates, (2,) each

``state`` is any pytree. The analytic JAX plant, the MJX plant and the MuJoCo C plant all
implement it, so one controller and one rollout drive each of them.
"""

from __future__ import annotations

from typing import Any, Protocol, Tuple


class Plant(Protocol):
    def init(self, theta0, omega0) -> Any: ...

    def step(self, state: Any, tau, dt: float) -> Any: ...

    def observe(self, state: Any) -> Tuple[Any, Any]: ...
