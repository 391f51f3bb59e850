"""LLVM intrinsics for numba kernels: prefetch, fused multiply-add, non-temporal stores.

**Prefetch.** A streaming kernel that reads a few arrays row by row
(``kernels._lean_chunk``: the state rows q, w, vp of a block; ``fire_forces.force_chunk``:
positions, velocities, forces and the grouped list) keeps the hardware prefetcher busy on
many streams at once; at N = 2^21 it was measured to leave the loop waiting on memory.
Asking for the rows a fixed distance ahead (LLVM's ``llvm.prefetch``, which compiles to
``prefetcht0``/``prefetchw``) lets the loads overlap the arithmetic. A prefetch changes no
value: it is a hint, never faults, and the kernels that use it stay bitwise the same
(tests/test_kernels.py, tests/test_fire_forces.py).

**Fused multiply-add.** ``fma(x, y, z)`` is x * y + z rounded once (IEEE 754
fusedMultiplyAdd, LLVM's ``llvm.fma.f64``, one ``vfmadd`` instruction on any x86-64 with FMA3
and on every ARM64; a correctly rounded libm call elsewhere). numba compiles without
fastmath, so LLVM never fuses a product and a sum by itself: writing the fusion out keeps
the result the same bits on every machine while halving the arithmetic of the contact
loops (``kernels._acc``; 17 -> 10 operations per contact undamped, 27 -> 16 damped), and
the SLP vectoriser packs it like any other operation.

**Non-temporal stores.** ``store_nt2(arr, flat_index, x, y)`` writes two float64 with one
16-byte ``movntpd``, which sends the line to memory without reading it first (no
write-allocate); ``store_fence()`` orders such stores before anything another thread does
after it. The one-vector step at N >= 2^19 writes q_next and vp_next this way
(``kernels._finish_flat1``).
"""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic


@intrinsic
def prefetch(typingctx, arr, index, rw):
    """Prefetch the cache line holding element ``index`` of ``arr``'s flat (C-order) data.

    ``rw`` is a literal 0 (to be read) or 1 (to be written). Locality 3 (keep in all cache
    levels), data cache. The index is not bounds-checked and need not be in range: the
    address is only a hint to the processor.
    """
    if not isinstance(arr, types.Array) or not isinstance(index, types.Integer):
        return None
    if not isinstance(rw, types.IntegerLiteral) or rw.literal_value not in (0, 1):
        return None
    rw_value = rw.literal_value

    def codegen(context, builder, signature, args):
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        idx = context.cast(builder, args[1], signature.args[1], types.intp)
        ptr = builder.gep(ary.data, [idx])  # no inbounds: the address may be past the end
        ptr = builder.bitcast(ptr, cgutils.voidptr_t)  # one declaration for all dtypes
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(ir.VoidType(), [cgutils.voidptr_t, i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0")
        builder.call(fn, [ptr, i32(rw_value), i32(3), i32(1)])
        return context.get_dummy_value()

    return types.void(arr, index, rw), codegen


@intrinsic
def fma(typingctx, x, y, z):
    """x * y + z with a single rounding (float64), LLVM's ``llvm.fma.f64``."""
    if not all(isinstance(t, (types.Float, types.Integer)) for t in (x, y, z)):
        return None

    def codegen(context, builder, signature, args):
        f64 = ir.DoubleType()
        vals = [context.cast(builder, v, t, types.float64)
                for v, t in zip(args, signature.args, strict=True)]
        fnty = ir.FunctionType(f64, [f64, f64, f64])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.fma.f64")
        return builder.call(fn, vals)

    return types.float64(x, y, z), codegen


@intrinsic
def store_nt2(typingctx, arr, index, x, y):
    """arr.flat[index], arr.flat[index + 1] = x, y (float64) as one 16-byte non-temporal
    store (``movntpd``): the line is written to memory without being read first (no
    write-allocate) and is not kept in cache. The address (data + 8 index bytes) must be
    16-byte aligned, or the store faults: callers check (``kernels._aligned16``)."""
    if not isinstance(arr, types.Array) or arr.dtype != types.float64:
        return None
    if not isinstance(index, types.Integer):
        return None

    def codegen(context, builder, signature, args):
        f64 = ir.DoubleType()
        vty = ir.VectorType(f64, 2)
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        idx = context.cast(builder, args[1], signature.args[1], types.intp)
        ptr = builder.bitcast(builder.gep(ary.data, [idx], inbounds=True), vty.as_pointer())
        vec = ir.Constant(vty, ir.Undefined)
        vec = builder.insert_element(vec, context.cast(builder, args[2], signature.args[2],
                                                       types.float64), ir.IntType(32)(0))
        vec = builder.insert_element(vec, context.cast(builder, args[3], signature.args[3],
                                                       types.float64), ir.IntType(32)(1))
        inst = builder.store(vec, ptr, align=16)
        inst.set_metadata("nontemporal", builder.module.add_metadata([ir.IntType(32)(1)]))
        return context.get_dummy_value()

    return types.void(arr, index, x, y), codegen


@intrinsic
def store_fence(typingctx):
    """A full memory fence (LLVM ``fence seq_cst``: ``mfence`` on x86-64, ``dmb ish`` on
    ARM64): every store before it, non-temporal ones included, is visible to other threads
    before any memory access after it. Non-temporal stores are weakly ordered, so a loop
    that makes them ends with this before another thread may read the lines."""
    def codegen(context, builder, signature, args):
        builder.fence("seq_cst")
        return context.get_dummy_value()

    return types.void(), codegen
