"""Plain Python values from what HDF5 and netCDF attributes hold (numpy scalars, 0-d arrays,
bytes), so that metadata compares, prints and serialises to JSON as numbers and strings."""

from __future__ import annotations

import numpy as np


def plain(v):
    """numpy scalars and 0-d arrays to Python numbers, bytes to str; anything else as is."""
    if isinstance(v, np.ndarray) and v.ndim == 0:
        v = v[()]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, bytes):
        v = v.decode()
    return v
