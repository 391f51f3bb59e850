"""Stage 2: the contact operator of a packing, the sparse Hessian D and damping matrix B
(the paper's appendix, Eqs. A2-A11), and their matrix-free products."""
