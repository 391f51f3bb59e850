"""The kernel seam: the few array operations the integrator of Eq. (1) needs.

A backend owns the contact data and the state arrays in its own memory and offers

- ``prepare(op, positions)``: move the contact operator and the reference positions
  r_i(0) [n, 2] of its active particles to the backend;
- ``force(data, eta, q, v)``: -(D q) - eta (B/eta_n) v for a block [n, 2, nb];
- ``fourier(r0, q, v, k, fixed)``: u_dot(k_b, t) = sum_i v_i e^{-I k_b . r_i} per column
  (Eq. (5)), returned as a host complex array [2, nb] (x and y components);
- ``dot(x, y)``: sum_i x_i . y_i per column, host array [nb];
- ``phases(data, k)``: the table cos, sin(k_b . r_i(0)) the records use;
- ``advance(data, state, ...)``: many fused integrator steps per call, with the records of
  the sampled steps returned as a host array (see ``kernels.vv_steps``);
- ``asarray`` / ``to_host``: moving blocks in and out.

``"numba"`` (CPU, :mod:`granular_sound.dynamics.kernels`) is always there; ``"jax"``
(:mod:`granular_sound.dynamics.jax_backend`, CPU or GPU) when JAX is installed. An accelerator
backend implements the same methods and is checked against the CPU one on the same input.
Select one by name with :func:`get_backend`.
"""

from __future__ import annotations

import importlib.util

import numpy as np

from granular_sound.dynamics import kernels
from granular_sound.dynamics.state import OperatorData, StepState
from granular_sound.errors import InputError
from granular_sound.operators import products


class NumbaBackend:
    """CPU backend: parallel numba kernels over particles, the block index innermost."""

    name = "numba"

    def __init__(self, parallel: bool | None = None):
        self._parallel = parallel

    def parallel(self, n: int) -> bool:
        """Parallel loops for n particles: forced by the constructor, else N >= 8192."""
        return kernels.use_parallel(n) if self._parallel is None else bool(self._parallel)

    def prepare(self, op, positions: np.ndarray) -> OperatorData:
        return OperatorData(
            offsets=np.ascontiguousarray(op.offsets, dtype=np.int64),
            neighbors=np.ascontiguousarray(op.neighbors, dtype=np.int32),
            nx=np.ascontiguousarray(op.nx, dtype=np.float64),
            ny=np.ascontiguousarray(op.ny, dtype=np.float64),
            a=np.ascontiguousarray(op.a, dtype=np.float64),
            r0=np.ascontiguousarray(positions, dtype=np.float64),
            n=int(len(op.offsets) - 1),
        )

    def asarray(self, x: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(x, dtype=np.float64)

    def to_host(self, x) -> np.ndarray:
        return np.asarray(x)

    def force(self, data: OperatorData, eta: float, q, v):
        out = np.empty_like(q)
        products.force_block(data.offsets, data.neighbors, data.nx, data.ny, data.a,
                            float(eta), q, v, out)
        return out

    def fourier(self, r0, q, v, k: np.ndarray, fixed: bool) -> np.ndarray:
        nb = q.shape[2]
        part = np.empty((kernels.n_chunks(q.shape[0]), 4, nb))
        out = np.empty((4, nb))
        kx = np.ascontiguousarray(k[:, 0], dtype=np.float64)
        ky = np.ascontiguousarray(k[:, 1], dtype=np.float64)
        kernels.fourier_block(r0, q, v, kx, ky, bool(fixed), part, out)
        return np.stack([out[0] + 1j * out[1], out[2] + 1j * out[3]])

    def dot(self, x, y) -> np.ndarray:
        nb = x.shape[2]
        part = np.empty((kernels.n_chunks(x.shape[0]), 1, nb))
        out = np.empty(nb)
        kernels.block_dot(x, y, part, out)
        return out

    def new_state(self, step: int, q, vp, w, diss, pow_prev) -> StepState:
        return StepState(int(step), self.asarray(q), self.asarray(vp), self.asarray(w),
                         np.array(diss, dtype=np.float64), np.array(pow_prev, dtype=np.float64),
                         np.empty_like(q), np.empty_like(vp))

    def phases(self, data: OperatorData, k: np.ndarray):
        """cos, sin(k_b . r_i(0)) [n, nb] for the records of ``advance``."""
        kx = np.ascontiguousarray(k[:, 0], dtype=np.float64)
        ky = np.ascontiguousarray(k[:, 1], dtype=np.float64)
        ph_c = np.empty((data.n, len(kx)))
        ph_s = np.empty((data.n, len(kx)))
        kernels.phase_table(data.r0, kx, ky, ph_c, ph_s)
        return ph_c, ph_s

    def advance(self, data: OperatorData, state: StepState, eta: float, dt: float,
                n_steps: int, sample_every: int, k: np.ndarray, phases, fixed: bool,
                snap_step: int = -1):
        """Advance ``state`` in place by ``n_steps`` (``phases`` from :meth:`phases`).

        Returns (records [n_rec, 8, nb] of the sampled steps in (step, step + n_steps],
        index of the first of them, (q, v) at ``snap_step`` or None).
        """
        nb = state.q.shape[2]
        s = int(sample_every)
        first = state.step // s + 1
        last = (state.step + n_steps) // s
        records = np.zeros((max(0, last - first + 1), kernels.N_REC_FIELDS, nb))
        part = np.empty((kernels.n_chunks(data.n), kernels.N_PART_FIELDS, nb))
        want_snap = state.step < snap_step <= state.step + n_steps
        snap_q = np.zeros_like(state.q) if want_snap else np.zeros((1, 2, nb))
        snap_v = np.zeros_like(state.q) if want_snap else np.zeros((1, 2, nb))
        kx = np.ascontiguousarray(k[:, 0], dtype=np.float64)
        ky = np.ascontiguousarray(k[:, 1], dtype=np.float64)
        if nb == 1:  # one vector: the half contact list
            if data.half is None:
                data.half = kernels.half_list(data.offsets, data.neighbors, data.nx, data.ny,
                                              data.a)
            half, hbuf, hforce = data.half, kernels.half_buffer(), np.empty(2 * data.n)
        else:
            half, hbuf, hforce = kernels.NO_HALF, np.empty((1, 1)), np.empty(0)
        kernels.vv_steps(data.offsets, data.neighbors, data.nx, data.ny, data.a, float(eta),
                         float(dt), int(state.step), int(n_steps), s, int(first), phases[0],
                         phases[1], kx, ky, bool(fixed), state.q, state.q_spare, state.vp,
                         state.vp_spare, state.w, state.diss, state.pow_prev, records, part,
                         int(snap_step) if want_snap else -1, snap_q, snap_v,
                         self.parallel(data.n), half, hbuf, hforce)
        if n_steps % 2:
            state.q, state.q_spare = state.q_spare, state.q
            state.vp, state.vp_spare = state.vp_spare, state.vp
        state.step += int(n_steps)
        return records, first, ((snap_q, snap_v) if want_snap else None)


_BACKENDS = {"numba": NumbaBackend}
_OPTIONAL = {"jax": "jax"}  # backend name -> the package it needs (imported lazily)


def _jax_backend():
    from granular_sound.dynamics.jax_backend import JaxBackend

    return JaxBackend()


_FACTORIES = {"jax": _jax_backend}


def available_backends() -> tuple[str, ...]:
    """Names of the backends that can run here (optional ones only if installed)."""
    return tuple(_BACKENDS) + tuple(k for k, pkg in _OPTIONAL.items()
                                    if importlib.util.find_spec(pkg) is not None)


def get_backend(name: str | object = "numba"):
    """The backend called ``name`` (or ``name`` itself if it is already a backend)."""
    if not isinstance(name, str):
        return name
    if name in _BACKENDS:
        return _BACKENDS[name]()
    if name in _OPTIONAL:
        if importlib.util.find_spec(_OPTIONAL[name]) is None:
            raise InputError(f"backend {name!r} needs the {_OPTIONAL[name]} package, which is "
                             f'not installed: pip install "granular-sound[{name}]"')
        return _FACTORIES[name]()
    raise InputError(f"backend {name!r}: available backends are "
                     f"{', '.join(available_backends())}")
