"""The standard inertial parameter vector ``pi`` (22,) of a FiveBarParams, and back.

``pi`` is what the dynamics are linear in (``identification.regressor``: tau = Y pi) and what
the identification estimates and Monte Carlo draws from its covariance, in this order (SI):

* per link k = 2, 3, 4, 5: ``m{k}`` [kg], ``hx{k}``, ``hy{k}`` [kg m] (first moments about the
  link's proximal joint in the link frame: x along the link, y at +90 deg), ``izz{k}``
  [kg m^2] (moment of inertia about the proximal joint);
* per actuated joint j = 2, 5: ``ia{j}`` armature [kg m^2], ``fv{j}`` viscous [N m s/rad],
  ``fc{j}`` Coulomb [N m].

``FiveBarParams`` -> ``pi`` folds the payload point mass at P into link 3 (P is link 3's distal
end), so ``params_from_vector`` returns ``payload_mass = 0``; the dynamics are the same.
The Stribeck term and the tanh smoothing of Coulomb friction are not in ``pi``: they are taken
from the template params.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from fivebar_jax.model.friction import FRICTION_TERMS
from fivebar_jax.model.params import FiveBarParams

LINKS = (2, 3, 4, 5)
JOINTS = (2, 5)
# per actuated joint: (prefix in pi, ActuatorParams field): the armature, then every friction
# coefficient the torque is linear in (model.friction.FRICTION_TERMS with a column)
JOINT_PARAMS = (("ia", "armature"),) + tuple((t.column, t.name) for t in FRICTION_TERMS
                                             if t.column)
PARAM_NAMES = tuple(
    [f"{q}{k}" for k in LINKS for q in ("m", "hx", "hy", "izz")]
    + [f"{q}{j}" for j in JOINTS for q, _ in JOINT_PARAMS]
)
N_PARAMS = len(PARAM_NAMES)  # 22


def vector_from_params(p: FiveBarParams):
    """Standard parameters (22,) of ``p``; the payload at P is folded into link 3."""
    m, r, beta, izz_c = p.mass, p.com_distance, p.com_angle, p.inertia
    hx, hy = m * r * jnp.cos(beta), m * r * jnp.sin(beta)
    izz = izz_c + m * r**2
    mp, l3 = p.payload_mass, p.lengths[2]
    fold = jnp.array([0.0, 1.0, 0.0, 0.0])  # link 3 only
    m = m + fold * mp
    hx = hx + fold * mp * l3
    izz = izz + fold * mp * l3**2
    links = jnp.stack([m, hx, hy, izz], axis=-1).reshape(-1)  # (16,) link-major
    a = p.actuators
    joints = jnp.stack([getattr(a, name) for _, name in JOINT_PARAMS], axis=-1).reshape(-1)
    return jnp.concatenate([links, joints])


def params_from_vector(pi, template: FiveBarParams) -> FiveBarParams:
    """FiveBarParams with the inertia and friction of ``pi`` (22,) and everything else
    (geometry, gravity, drive-train data, Stribeck, smoothing) of ``template``.

    Needs every link mass > 0. Gives payload_mass = 0 (the payload lives in link 3).
    """
    pi = jnp.asarray(pi)
    links = pi[:16].reshape(4, 4)
    m, hx, hy, izz = links[:, 0], links[:, 1], links[:, 2], links[:, 3]
    joints = pi[16:].reshape(2, len(JOINT_PARAMS))
    h2 = hx**2 + hy**2
    # sqrt has an infinite derivative at 0; the safe form keeps jacfwd finite when hy = hx = 0.
    safe = jnp.where(h2 > 0, h2, 1.0)
    r = jnp.where(h2 > 0, jnp.sqrt(safe), 0.0) / m
    beta = jnp.where(h2 > 0, jnp.arctan2(hy, jnp.where(h2 > 0, hx, 1.0)), 0.0)
    a = dataclasses.replace(template.actuators, **{name: joints[:, i]
                                                   for i, (_, name) in enumerate(JOINT_PARAMS)})
    return template.replace(mass=m, inertia=izz - h2 / m, com_distance=r, com_angle=beta,
                            payload_mass=jnp.zeros_like(template.payload_mass), actuators=a)
