"""The LLVM intrinsics (intrinsics.py): prefetch emits the processor's prefetch instructions,
changes no value and accepts only literal read/write flags; fma rounds once; the
non-temporal pair store writes its values with movntpd."""

import platform
from fractions import Fraction

import numpy as np
import pytest
from numba import njit
from numba.core.errors import TypingError

from granular_sound.accel.intrinsics import fma, prefetch, store_fence, store_nt2


@njit(cache=False)
def _sum_with_prefetch(x, ahead):
    s = 0.0
    for i in range(x.size):
        prefetch(x, i + ahead, 0)  # past the end near the last rows: a hint, no fault
        prefetch(x, i + ahead, 1)
        s += x[i]
    return s


def test_prefetch_changes_no_value_and_may_point_past_the_end():
    x = np.random.default_rng(3).standard_normal(10_001)
    expected = 0.0
    for v in x:  # the same order of additions
        expected += v
    assert _sum_with_prefetch(x, 64) == expected
    assert _sum_with_prefetch(x, 1 << 20) == expected


def test_prefetch_compiles_to_prefetch_instructions():
    x = np.ones(16)
    _sum_with_prefetch(x, 8)
    assert "llvm.prefetch" in next(iter(_sum_with_prefetch.inspect_llvm().values()))
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return
    asm = next(iter(_sum_with_prefetch.inspect_asm().values())).lower()
    assert "prefetcht0" in asm  # rw = 0
    assert "prefetchw" in asm   # rw = 1


def test_prefetch_works_for_any_dtype_and_dimension():
    @njit(cache=False)
    def f(a, b):
        prefetch(a, 5, 0)
        prefetch(b, 3, 1)
        return a[1, 0, 1] + b[2]

    a = np.arange(12.0).reshape(3, 2, 2)
    b = np.arange(6, dtype=np.int32)
    assert f(a, b) == 5.0 + 2


def test_prefetch_refuses_a_non_literal_flag():
    @njit(cache=False)
    def g(x, rw):
        prefetch(x, 0, rw)
        return x[0]

    with pytest.raises(TypingError):
        g(np.ones(4), 1)


@njit(cache=False)
def _fma(x, y, z):
    return fma(x, y, z)


def test_fma_rounds_once():
    x = 1.0 + 2.0**-30
    # x * x = 1 + 2^-29 + 2^-60 exactly; the product rounded first loses the 2^-60
    assert x * x - (1.0 + 2.0**-29) == 0.0
    assert _fma(x, x, -(1.0 + 2.0**-29)) == 2.0**-60
    assert _fma(2, 3.0, 4) == 10.0
    rng = np.random.default_rng(5)
    a, b, c = rng.standard_normal((3, 1000))
    got = np.array([_fma(*t) for t in zip(a, b, c, strict=True)])
    exact = [float(Fraction(p) * Fraction(q) + Fraction(r))
             for p, q, r in zip(a, b, c, strict=True)]
    assert np.array_equal(got, exact)  # correctly rounded: the nearest double to the exact value


@njit(cache=False)
def _nt_copy(dst, src):
    for i in range(src.shape[0]):
        store_nt2(dst, 2 * i, src[i, 0] + 1.0, src[i, 1] * 2.0)
    store_fence()


def test_non_temporal_pair_store_writes_the_values():
    src = np.random.default_rng(2).standard_normal((1001, 2))
    dst = np.zeros((1001, 2))
    _nt_copy(dst, src)
    np.testing.assert_array_equal(dst[:, 0], src[:, 0] + 1.0)
    np.testing.assert_array_equal(dst[:, 1], src[:, 1] * 2.0)
    assert "!nontemporal" in next(iter(_nt_copy.inspect_llvm().values()))
    if platform.machine().lower() in ("x86_64", "amd64"):
        assert "movntpd" in next(iter(_nt_copy.inspect_asm().values())).lower()
