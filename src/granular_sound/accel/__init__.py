"""Compiler support for the kernels: LLVM intrinsics (prefetch, fused multiply-add,
non-temporal stores), the SLP-vectoriser flag of numba, and the JAX set-up."""
