"""The interface every illumination-recovery method shares (scikit-learn's estimator pattern).

A method is configured by keyword hyper-parameters in its constructor, which stores them as given;
``fit(transport, image)`` validates them and the data, solves, leaves fitted state in attributes
ending in ``_`` (``lighting_``, ``timings_``, ...) and returns a `Lighting`.
"""

import inspect
import math
import time
from contextlib import contextmanager
from numbers import Integral, Real

import numpy as np

from .._threads import one_blas_thread
from ..errors import InputError
from ..lighting import Lighting
from ..transport import PAPER_DIRECTIONS

__all__ = ["Method", "Interval", "Options", "top_k"]


class Interval:
    """A numeric constraint: ``kind`` (Integral or Real) within [low, high] (closed ends unless stated)."""

    def __init__(self, kind, low=None, high=None, *, closed="both"):
        self.kind, self.low, self.high, self.closed = kind, low, high, closed

    def accepts(self, v):
        if isinstance(v, bool) or not isinstance(v, self.kind) or (isinstance(v, Real) and not math.isfinite(v)):
            return False
        lo_ok = self.low is None or (v >= self.low if self.closed in ("both", "left") else v > self.low)
        hi_ok = self.high is None or (v <= self.high if self.closed in ("both", "right") else v < self.high)
        return lo_ok and hi_ok

    def __str__(self):
        kind = "an int" if self.kind is Integral else "a float"
        lb = "[" if self.closed in ("both", "left") and self.low is not None else "("
        rb = "]" if self.closed in ("both", "right") and self.high is not None else ")"
        lo = "-inf" if self.low is None else self.low
        hi = "inf" if self.high is None else self.high
        return f"{kind} in {lb}{lo}, {hi}{rb}"


class Options:
    """A constraint: one of the given values."""

    def __init__(self, *values):
        self.values = values

    def accepts(self, v):
        return any(v is x or (type(v) is type(x) and v == x) for x in self.values)

    def __str__(self):
        return "one of " + ", ".join(repr(v) for v in self.values)


class Method:
    """Base class of the recovery methods.

    Subclasses set ``name`` and ``_parameter_constraints`` (parameter → list of constraints, any of
    which may accept) and implement ``_fit(transport, b)``, where ``b`` is the (d, C) image divided
    by the pixels' albedo chroma, returning a `Lighting`.

    ``default_directions`` is the grid N that 'recover', 'batch' and the demo fit the method on
    when no N is given: the paper's 977 for the paper's method and its baselines (Sec. 6.1.2), a
    measured default for our own (`sparselight.transport.DEFAULT_DIRECTIONS`).
    """

    name = "method"
    _parameter_constraints: dict = {}
    default_directions = PAPER_DIRECTIONS

    @classmethod
    def _param_names(cls):
        sig = inspect.signature(cls.__init__)
        return [p.name for p in sig.parameters.values() if p.name != "self"]

    def get_params(self):
        """The hyper-parameters as a dict, read from the constructor's signature."""
        return {k: getattr(self, k) for k in self._param_names()}

    def __repr__(self):
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({args})"

    def validate_params(self):
        for key, value in self.get_params().items():
            constraints = self._parameter_constraints.get(key, [])
            if constraints and not any(c.accepts(value) for c in constraints):
                allowed = " or ".join(str(c) for c in constraints)
                raise InputError(
                    f"The {key!r} parameter of {type(self).__name__} must be {allowed}. Got {value!r} instead."
                )

    @staticmethod
    def _pixels(transport, image):
        """Geometry-pixel values (d, C) of a full image or a pixel vector, divided by albedo chroma."""
        img = np.asarray(image)
        if (
            img.ndim >= 2
            and img.shape[:2] == transport.image_shape
            and not (img.ndim == 2 and img.shape[0] == transport.n_pixels)
        ):
            b = transport.from_image(img)
        else:
            if (
                img.ndim not in (1, 2)
                or img.shape[0] != transport.n_pixels
                or (img.ndim == 2 and img.shape[1] not in (1, 3))
            ):
                h, w = transport.image_shape
                raise InputError(
                    f"image must have shape ({h}, {w}[, 3]) or ({transport.n_pixels},[ 3]) (d geometry pixels); got "
                    f"{img.shape}"
                )
            b = np.asarray(img, dtype=np.float64)
        if not np.all(np.isfinite(b)):
            raise InputError("image has NaN or infinite values")
        b = b.reshape(transport.n_pixels, -1)
        return b / transport.chroma if b.shape[1] == 3 else b

    def fit(self, transport, image):
        """Recover the lighting of ``image``.

        Parameters
        ----------
        transport : Transport
            The scene's light transport.
        image : (H, W), (H, W, 3), (d,) or (d, 3) array_like
            Linear radiance, a full image matching the camera or its geometry pixels.

        Returns
        -------
        Lighting
            Also stored as ``self.lighting_``; seconds in ``self.timings_``.
        """
        self.validate_params()
        b = self._pixels(transport, image)
        self.timings_ = {"basis_s": 0.0, "solve_s": 0.0}
        with one_blas_thread():  # see sparselight._threads
            lighting = self._fit(transport, b)
        lighting = Lighting(
            lighting.sh,
            lighting.directions,
            lighting.irradiance,
            self.name,
            {**_jsonable(self.get_params()), **lighting.params},
            dict(self.timings_),
        )
        self.lighting_ = lighting
        return lighting

    @contextmanager
    def _timed(self, key):
        t0 = time.perf_counter()
        yield
        self.timings_[key] = self.timings_.get(key, 0.0) + time.perf_counter() - t0

    def _fit(self, transport, b):  # pragma: no cover - abstract
        raise NotImplementedError


def _jsonable(params):
    return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in params.items()}


def top_k(x, k):
    """Indices of the k largest entries of a non-negative (N,) vector, ignoring zeros; sorted descending."""
    order = np.argsort(-x, kind="stable")[: int(k)]
    return order[x[order] > 0]
