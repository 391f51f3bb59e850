"""Software prefetch for numba kernels: ``prefetch(arr, flat_index, rw)``.

A streaming kernel that reads a few arrays row by row (``kernels._lean_chunk``: the state
rows q, w, vp of a block; ``fire_forces.force_chunk``: positions, velocities, forces and
the grouped list) keeps the hardware prefetcher busy on many streams at once; at N = 2^21
it was measured to leave the loop waiting on memory. Asking
for the rows a fixed distance ahead (LLVM's ``llvm.prefetch``, which compiles to
``prefetcht0``/``prefetchw``) lets the loads overlap the arithmetic. A prefetch changes no
value: it is a hint, never faults, and the kernels that use it stay bitwise the same
(tests/test_kernels.py, tests/test_fire_forces.py).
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
