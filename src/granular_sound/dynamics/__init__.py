"""Stage 4: the linear equation of motion m q'' = -D q - B q' (Eq. 1) from standing waves:
wave vectors and initial velocities, time steps, integrator kernels, backends, run files."""
