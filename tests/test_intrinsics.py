"""The software-prefetch intrinsic (intrinsics.py): it emits the processor's prefetch
instructions, changes no value, and accepts only literal read/write flags."""

import platform

import numpy as np
import pytest
from numba import njit
from numba.core.errors import TypingError

from granular_sound.intrinsics import fma, prefetch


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
