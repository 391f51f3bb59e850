"""The state a backend holds: contact data on the device and the integrator state."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class OperatorData:
    """Contact data and reference positions [n, 2] on the backend."""

    offsets: object
    neighbors: object
    nx: object
    ny: object
    a: object
    r0: object
    n: int
    half: object = None  # kernels.half_list, built by the numba backend on first need


@dataclass
class StepState:
    """The integrator state after ``step`` completed steps (see ``kernels.vv_steps``).

    q = q_{p}, vp = vp_{p}, w = w_{p-1/2} for p = step + 1, each [n, 2, nb] (d0, d0/t0);
    ``diss`` [nb] the dissipated energy W so far and ``pow_prev`` [nb] the last dissipation
    power vp.B vp (k_n d0^2 / t0), for the trapezoid rule. ``q_spare``, ``vp_spare`` are the
    double buffers of the numba backend.
    """

    step: int
    q: object
    vp: object
    w: object
    diss: object
    pow_prev: object
    q_spare: object = None
    vp_spare: object = None
