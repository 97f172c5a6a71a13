"""Small array helpers shared by the modules that cache derived data."""

import numpy as np


def readonly(a):
    """``a`` as a C-contiguous array that cannot be written (cached data is shared, never changed)."""
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a
