"""Error metrics between a ground-truth image and a recovery, over the geometry pixels.

The paper's "RMS" (Sec. 6.1.3, DESIGN.md §1) is r(I, I') = sqrt(‖I − I'‖² / d) on the scale where
the truth's maximum over the geometry pixels is 255. It is always reported; the relative L2 error
‖I − I'‖ / ‖I‖ is reported beside it (scale-free, and not dominated by one bright pixel's scale).
"""

import numpy as np

__all__ = ["rms255", "relative_l2", "image_errors"]


def _flat(truth, estimate):
    a = np.asarray(truth, dtype=np.float64)
    b = np.asarray(estimate, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"truth and estimate must have the same shape; got {a.shape} and {b.shape}")
    return a.reshape(a.shape[0], -1), b.reshape(b.shape[0], -1)


def rms255(truth, estimate, mask=None):
    """The paper's RMS over (d,) or (d, C) geometry-pixel values, truth scaled to a maximum of 255.

    ``mask``, a bool array over the leading axes (e.g. (H, W) for full images), restricts the mean
    to those pixels; the scale stays the truth's maximum over all of them.
    """
    a, b = _flat(truth, estimate)
    scale = 255.0 / max(float(a.max()), 1e-300)
    if mask is not None:
        a, b = np.asarray(truth, dtype=np.float64)[mask], np.asarray(estimate, dtype=np.float64)[mask]
    return float(np.sqrt(np.mean(((a - b) * scale) ** 2)))


def relative_l2(truth, estimate):
    """‖I − I'‖ / ‖I‖ over the geometry pixels."""
    a, b = _flat(truth, estimate)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(a), 1e-300))


def image_errors(truth, estimate):
    """Both metrics as a dict: {"rms255": ..., "rel_l2": ...}."""
    return {"rms255": rms255(truth, estimate), "rel_l2": relative_l2(truth, estimate)}
