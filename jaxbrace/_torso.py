"""Torso impedance: per-ring diagonal mass-spring-damper about the rest pose, Eq. (26).

The wrench is a generalised force on q (the brace pushes the torso with F_e, the
torso pushes back with -F_e). For the translational coordinates this is exactly a
force at the ring origin; for the rotation-vector coordinates it is a rotational
spring-damper on theta, which has the potential 1/2 dtheta^T K dtheta and so keeps
the energy balance exact. The rest pose is taken static (chi_e' = chi_e'' = 0).
"""

import jax.numpy as jnp

from ._types import Torso


def torso_wrench(torso: Torso, q, qd, qdd):
    """(18,) F_e = M_T qdd + C_T qd + K_T (q - chi_e), the wrench the brace exerts on the torso."""
    return (
        torso.mass.reshape(-1) * qdd
        + torso.damping.reshape(-1) * qd
        + torso.stiffness.reshape(-1) * (q - torso.rest_pose)
    )


def torso_energy(torso: Torso, q, qd):
    """Kinetic plus elastic energy (J) stored in the torso model."""
    dq = q - torso.rest_pose
    return 0.5 * jnp.sum(torso.mass.reshape(-1) * qd**2 + torso.stiffness.reshape(-1) * dq**2)
