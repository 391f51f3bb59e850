"""granular-sound: sound damping in jammed frictionless granular packings.

Implements the numerical study of Saitoh & Mizuno, "Sound damping in frictionless
granular materials: the interplay between configurational disorder and inelasticity".
Units throughout: mean diameter d0 = 1, mass m = 1, stiffness k_n = 1, t0 = sqrt(m/k_n) = 1.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("granular-sound")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
