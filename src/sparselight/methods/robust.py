"""Robust fitting around any method: iteratively reweighted least squares for photos that break the model.

Glossy highlights on a table top and registration error along edges (paper Sec. 6.3.4) are
outliers for a least-squares fit; `RobustMethod` down-weights them with a robust loss (Huber,
Tukey or Cauchy) at a scale estimated from the residuals, refitting the wrapped method each time.
"""

from numbers import Integral, Real

import numpy as np

from ..errors import InputError
from ..lighting import Lighting
from .base import Interval, Method, Options

__all__ = ["RobustMethod"]

# -- robust fitting --------------------------------------------------------------------------------------

# Tuning constants c for 95% asymptotic efficiency under Gaussian noise (Holland & Welsch 1977).
_DEFAULT_C = {"huber": 1.345, "tukey": 4.685, "cauchy": 2.385}
_MAD_TO_SIGMA = 1.4826  # σ = 1.4826 · MAD for Gaussian residuals
# Lower bound on σ relative to the RMS pixel value: ~10 float32 ULPs, the resolution of T, so that
# pixels a noise-free fit matches exactly keep weight ~1 instead of dividing by σ = 0.
_SCALE_FLOOR = 1e-6


def _robust_weights(u, loss, c):
    """IRLS weights w(u) = ψ(u)/u of standardised residuals u ≥ 0."""
    if loss == "huber":
        return np.minimum(1.0, c / np.maximum(u, 1e-300))
    if loss == "tukey":
        return np.where(u < c, (1.0 - (u / c) ** 2) ** 2, 0.0)
    return 1.0 / (1.0 + (u / c) ** 2)  # cauchy


class _BaseMethod:
    """Constraint for RobustMethod's ``base``: a registered method name or a Method instance."""

    def accepts(self, v):
        from . import METHODS

        return isinstance(v, Method) or (isinstance(v, str) and v in METHODS and v != "robust")

    def __str__(self):
        from . import METHODS

        return "a Method or one of " + ", ".join(repr(m) for m in METHODS if m != "robust")


class RobustMethod(Method):
    """Iteratively reweighted least squares around any method, for photos that break the model.

    Parameters
    ----------
    base : str or Method, default="paper"
        The method to make robust: a registered name (with its default hyper-parameters) or a
        configured instance (copied, never fitted itself).
    n_iter : int, default=5
        Reweighted refits after the first, unweighted one (fewer when the weights settle:
        max |Δw| < 1e-3).
    loss : {"huber", "tukey", "cauchy"}, default="huber"
        ρ of the robust loss. Huber keeps every pixel with weight ≥ c/u; Tukey's bisquare gives 0
        to pixels beyond c σ (a hard rejection, better for highlights, but non-convex); Cauchy in
        between.
    scale : "mad" or float, default="mad"
        σ of the residuals: "mad" re-estimates it each round as 1.4826 · median |r| over all
        pixel values (the median absolute deviation about 0, where a model's residuals belong, so
        that at least half the pixels always keep a weight near 1 even when a base method's fit
        is biased); a number fixes it (linear radiance units).
    c : float, optional
        Tuning constant in units of σ; default 1.345 (Huber), 4.685 (Tukey), 2.385 (Cauchy).

    Attributes
    ----------
    weights_ : (d,) float64
        Final per-pixel weights in [0, 1] on the transport given to ``fit``.
    scale_ : float or None
        Final σ (None when ``n_iter`` = 0).
    n_iter_ : int
        Reweighted refits done.
    base_ : Method
        The fitted copy of the base method (its last, weighted fit).

    Notes
    -----
    Round 0 fits the base method on all pixels. Round j renders its lighting on the full
    transport, r = I_rec − I (per pixel p and channel c), u_p = sqrt(mean_c r_pc²) / σ,
    w_p = ψ(u_p)/u_p, and refits on ``transport.subset(rows, w)`` (rows with w > 0) with the pixel
    values scaled by √w_p, which minimises Σ_p w_p ‖(T x − I)_p‖² for the least-squares methods.
    The lighting is that of the last refit, rendered on the full transport like any other.
    """

    name = "robust"
    _parameter_constraints = {
        "base": [_BaseMethod()],
        "n_iter": [Interval(Integral, 0, 100)],
        "loss": [Options("huber", "tukey", "cauchy")],
        "scale": [Options("mad"), Interval(Real, 0, None, closed="neither")],
        "c": [Options(None), Interval(Real, 0, None, closed="neither")],
    }

    def __init__(self, base="paper", *, n_iter=5, loss="huber", scale="mad", c=None):
        self.base = base
        self.n_iter = n_iter
        self.loss = loss
        self.scale = scale
        self.c = c

    @property
    def default_directions(self):
        """The base method's grid N (`Method.default_directions`)."""
        return self._make_base().default_directions

    def _make_base(self):
        if isinstance(self.base, str):
            from . import get_method

            return get_method(self.base)
        return type(self.base)(**self.base.get_params())

    def _fit(self, transport, b):
        base = self._make_base()
        c = _DEFAULT_C[self.loss] if self.c is None else float(self.c)
        # The base's fit divides RGB values by the pixels' albedo chroma again: hand it raw values.
        raw = b * transport.chroma if b.shape[1] == 3 else b
        d = transport.n_pixels
        w = np.ones(d)
        lighting, sigma, n_done = None, None, 0
        for round_ in range(self.n_iter + 1):
            if round_ == 0:
                lighting = base.fit(transport, raw)
            else:
                rows = np.flatnonzero(w > 0)
                sub = transport.subset(rows, w[rows])
                lighting = base.fit(sub, raw[rows] * np.sqrt(w[rows])[:, None])
                n_done = round_
            for key, seconds in base.timings_.items():
                self.timings_[key] = self.timings_.get(key, 0.0) + seconds
            if round_ == self.n_iter:
                break
            r = lighting.render_on_grid(transport).reshape(d, -1) - raw
            if self.scale == "mad":
                sigma = _MAD_TO_SIGMA * float(np.median(np.abs(r)))
            else:
                sigma = float(self.scale)
            # Most pixels fitted exactly (noise-free data): σ would be 0; stop at float32 resolution.
            sigma = max(sigma, _SCALE_FLOOR * float(np.sqrt(np.mean(raw**2))), 1e-300)
            u = np.sqrt(np.mean(r**2, axis=1)) / sigma
            w_new = _robust_weights(u, self.loss, c)
            if not np.any(w_new > 0):
                raise InputError("the robust fit rejected every pixel; use loss='huber' or a larger c")
            settled = np.max(np.abs(w_new - w)) < 1e-3  # the last fit already used these weights
            w = w_new
            if settled:
                break
        self.weights_ = w
        self.scale_ = sigma
        self.n_iter_ = n_done
        self.base_ = base
        base_params = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in base.get_params().items()}
        params = {
            **{k: v for k, v in lighting.params.items() if k not in base_params},
            "base": base.name,
            "base_params": base_params,
            "c": c,
            "scale_estimate": sigma,
            "n_reweighted": n_done,
            "n_downweighted": int(np.sum(w < 0.5)),
            "n_rejected": int(np.sum(w == 0)),
        }
        return Lighting(lighting.sh, lighting.directions, lighting.irradiance, params=params)
