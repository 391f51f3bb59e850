"""Stage 1: jammed packings. Neighbour lists, the harmonic contact force law, FIRE on every
backend, packing generation, the contact network and its rattlers, the triangular crystal."""
