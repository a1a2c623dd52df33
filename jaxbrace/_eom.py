"""Equations of motion of brace plus torso, paper Eq. (1):

    M(q) qdd + C(q, qd) qd + G(q) + F_e + F_d = J(q)^T tau,

with F_e from the torso model (its mass term moves to the left-hand side) and
F_d an optional generalised disturbance.
"""

from typing import NamedTuple

import jax.numpy as jnp

from ._dynamics import (
    brace_terms,
    kinetic_energy,
    potential_energy,
)
from ._linalg import solve_block_lower_bidiagonal_transpose, solve_block_tridiagonal_spd
from ._torso import torso_energy, torso_wrench
from ._types import Brace, State, Torso


def _torso_free_wrench(torso: Torso, q, qd):
    return torso_wrench(torso, q, qd, jnp.zeros_like(q))


class DynamicsTerms(NamedTuple):
    """The state-dependent terms of Eq. (1), computed once and shared by controller and plant."""

    mass: jnp.ndarray  # (18, 18) M(q) of the brace
    bias: jnp.ndarray  # (18,) C(q, qd) qd + G(q)
    jacobian: jnp.ndarray  # (18, 18) d leg_lengths / dq
    lengths: jnp.ndarray  # (18,) leg lengths (m), for the stroke check


def dynamics_terms(brace: Brace, q, qd) -> DynamicsTerms:
    """M, C qd + G, J and the leg lengths at (q (18,), qd (18,)), sharing one pass over the
    leg geometry (`brace_terms`; the same numbers as mass_matrix, coriolis_forces,
    gravity_forces, jacobian and leg_lengths to rounding)."""
    t = brace_terms(brace, q, qd)
    return DynamicsTerms(mass=t.mass, bias=t.bias, jacobian=t.jacobian, lengths=t.lengths)


def actuator_forces_from_terms(terms: DynamicsTerms, generalized_force):
    """(18,) tau (N) with J^T tau = generalized_force (18,): block back-substitution over
    the platforms (J is block lower-bidiagonal), see `solve_block_lower_bidiagonal_transpose`."""
    return solve_block_lower_bidiagonal_transpose(terms.jacobian, generalized_force)


def forward_dynamics_from_terms(terms: DynamicsTerms, torso: Torso, q, qd, tau, disturbance=None):
    """(18,) qdd from precomputed terms; see forward_dynamics.

    M + M_T is block-tridiagonal (6 x 6 blocks of rings), solved by block elimination
    (`solve_block_tridiagonal_spd`)."""
    mass = terms.mass + jnp.diag(torso.mass.reshape(-1))
    rhs = terms.jacobian.T @ tau - terms.bias - _torso_free_wrench(torso, q, qd)
    if disturbance is not None:
        rhs = rhs - disturbance
    return solve_block_tridiagonal_spd(mass, rhs)


def forward_dynamics(brace: Brace, torso: Torso, q, qd, tau, disturbance=None):
    """(18,) qdd given pose q (18,), velocity qd (18,) and actuator forces tau (18,) in N."""
    terms = dynamics_terms(brace, q, qd)
    return forward_dynamics_from_terms(terms, torso, q, qd, tau, disturbance)


def generalized_inverse_dynamics(brace: Brace, torso: Torso, q, qd, qdd, disturbance=None):
    """(18,) J^T tau needed for the motion (q, qd, qdd) against the torso."""
    terms = brace_terms(brace, q, qd)
    out = terms.mass @ qdd + terms.bias + torso_wrench(torso, q, qd, qdd)
    if disturbance is not None:
        out = out + disturbance
    return out


def inverse_dynamics(brace: Brace, torso: Torso, q, qd, qdd, disturbance=None):
    """(18,) actuator forces tau (N) that produce the motion (q, qd, qdd) against the torso."""
    wrench = generalized_inverse_dynamics(brace, torso, q, qd, qdd, disturbance)
    return actuator_forces_from_terms(dynamics_terms(brace, q, qd), wrench)


def total_energy(brace: Brace, torso: Torso, state: State):
    """Kinetic + gravitational energy of the brace plus kinetic + elastic energy of the torso (J)."""
    q, qd = state
    return kinetic_energy(brace, q, qd) + potential_energy(brace, q) + torso_energy(torso, q, qd)
