"""Wave vectors, polarisations, initial velocities (Eq. (3)) and the Fourier transform (Eq. (5))."""

from __future__ import annotations

import numpy as np
import pytest

from granular_sound.dynamics.waves import (
    Mode,
    as_modes,
    check_mode,
    fourier_velocities,
    initial_velocities,
    max_k_index,
    mode_block,
    mode_product,
    mode_wave_vector,
    polarisation_vector,
    unit_vectors,
)
from granular_sound.errors import InputError
from granular_sound.geometry.box import Box
from granular_sound.jamming.crystal import triangular_crystal


def test_wave_vectors_and_nyquist_limit():
    box = Box(30.0, 15.0)
    assert np.allclose(mode_wave_vector(box, Mode(2, "L", "x")), [2 * np.pi * 2 / 30, 0])
    assert np.allclose(mode_wave_vector(box, Mode(3, "T", "y")), [0, 2 * np.pi * 3 / 15])
    # 450 particles: spacing l = sqrt(450/450) = 1, so n_max = floor(L / 2)
    assert max_k_index(box, 450, "x") == 15
    assert max_k_index(box, 450, "y") == 7
    check_mode(Mode(15, "L", "x"), box, 450)
    with pytest.raises(InputError, match=r"Nyquist.*accepted 1\.\.7"):
        check_mode(Mode(8, "L", "y"), box, 450)
    # the paper's system: N = 2^21 at phi = 0.9 allows its largest k ~ 2.93
    big = Box(1371.5, 1371.5)
    n_max = max_k_index(big, 2**21, "x")
    assert n_max == 724 and 2 * np.pi * n_max / 1371.5 > 2.93


@pytest.mark.parametrize("bad, match", [
    ((0, "L", "x"), "k index 0"),
    ((-1, "L", "x"), "k index -1"),
    ((1.5, "L", "x"), "k index 1.5"),
    ((1, "X", "x"), "polarisation 'X'"),
    ((1, "L", "z"), "direction 'z'"),
])
def test_bad_modes_are_input_errors(bad, match):
    with pytest.raises(InputError, match=match):
        Mode(*bad)


def test_mode_product_order_and_empty():
    modes = mode_product([1, 2], ["L", "T"], ["x", "y"])
    assert [m.label for m in modes[:4]] == ["Lx1", "Ly1", "Tx1", "Ty1"]
    assert len(modes) == 8
    with pytest.raises(InputError):
        as_modes([])


def test_polarisations():
    k = np.array([0.3, 0.4])
    khat, that = unit_vectors(k)
    assert np.allclose(khat, [0.6, 0.8])
    assert np.allclose(that, [-0.8, 0.6])  # t_hat = (-k_hat_y, k_hat_x)
    assert np.allclose(polarisation_vector(k, "L"), khat)
    assert np.allclose(polarisation_vector(k, "T"), that)
    assert abs(polarisation_vector(k, "T") @ k) < 1e-15


def test_initial_velocities_eq3():
    rng = np.random.default_rng(0)
    r = rng.random((50, 2)) * 10
    box = Box(10.0, 10.0)
    modes = [Mode(1, "L", "x"), Mode(2, "T", "y")]
    k, e = mode_block(box, modes)
    v = initial_velocities(r, k, e, amplitude=2e-3)
    assert v.shape == (50, 2, 2) and v.flags.c_contiguous
    for b in range(2):
        expect = 2e-3 * np.sin(r @ k[b])[:, None] * e[b][None, :]
        np.testing.assert_allclose(v[:, :, b], expect, rtol=0, atol=1e-18)
        np.testing.assert_allclose(initial_velocities(r, k[b], e[b], 2e-3), expect, atol=1e-18)


def test_fourier_velocities_of_a_standing_wave():
    """On a crystal row structure sum_i sin(k.r_i) e^{-ik.r_i} = -i N/2 exactly."""
    p = triangular_crystal(16, 16)
    modes = [Mode(1, "L", "x"), Mode(1, "T", "x"), Mode(2, "L", "y"), Mode(2, "T", "y")]
    k, e = mode_block(p.box, modes)
    a = 1e-3
    v = initial_velocities(p.positions, k, e, a)
    u_l, u_t = fourier_velocities(p.positions, v, k)
    for b, m in enumerate(modes):
        main, other = (u_l[b], u_t[b]) if m.pol == "L" else (u_t[b], u_l[b])
        assert abs(main - (-0.5j * a * p.n)) < 1e-15
        assert abs(other) < 1e-15
    # moving positions: against a direct sum
    rng = np.random.default_rng(1)
    q = 1e-3 * rng.standard_normal(v.shape)
    u_l, u_t = fourier_velocities(p.positions, v, k, displacements=q)
    pos = p.positions[:, :, None] + q
    phase = np.exp(-1j * np.einsum("ixb,bx->ib", pos, k))
    u = np.einsum("ixb,ib->xb", v, phase)
    khat, that = unit_vectors(k)
    np.testing.assert_allclose(u_l, (u * khat.T).sum(0), atol=1e-15)
    np.testing.assert_allclose(u_t, (u * that.T).sum(0), atol=1e-15)
