"""The modern peer: differentiable rendering (Mitsuba 3) fitting an environment map to the image.

What a user would pick today instead of a light-transport basis (issue #5): optimise the texels
of an equirectangular environment map by gradient descent through a differentiable path tracer,
until its render matches the image. `fit_envmap` does this with Mitsuba 3 and Adam on the same
scene, camera, meshes and albedo as the truth (`sparselight.reference.mitsuba_scene_dict`), direct
light only, and returns the map at a wall-clock budget and at convergence of one trajectory.

Model and choices (one parameter set for every scene and probe, the module constants below):

- **Map**: a 64 × 32 map in Mitsuba's own envmap layout (`sparselight.reference`, module
  docstring), i.e. a (33, 64) bitmap of samples at θ = π r/32 (row 16 on the horizon) and
  φ = π/2 − 2π(c + ½)/64, interpolated bilinearly by Mitsuba. It is gray (one value for R, G and
  B), as the experiment's images are gray. Only the upper hemisphere carries light (DESIGN.md §1):
  rows 17–32 (below the horizon) are held at 0. Row 0 samples one direction, the zenith, 64 times:
  it is tied to the mean of row 1.
- **Non-negativity by reparametrisation**: L = L₀ exp(u) with u free. Probes span five orders of
  magnitude (a sun texel against the sky), so additive Adam steps in L, which have one size for
  every texel, either crawl toward the sun or swamp the dim sky; a step in u is a *relative*
  change of a texel, the same for every probe. (Measured on the teacup under pedestrian_overpass
  with the plain loss below, 30 s each: L clamped at 0 with Adam steps of 0.05 / 0.2 / 1.0 × L₀
  reached RMS 13.0 / 8.6 / 6.5, exp(u) with a step of 0.05 reached 5.5.)
- **Start**: u = 0, the uniform sky L₀ whose render has the image's mean over the geometry pixels
  (one render of a unit sky at the iteration spp; principle: match the image's mean level).
- **Loss**: the squared error over the geometry pixels (the pixels every method sees) of the gray
  render (mean of RGB) against the image b, divided by b's mean square (scale-free), estimated
  free of the renderer's own noise: each iteration renders twice with independent seeds, and the
  loss is mean((I₁ − b)(I₂ − b)), unbiased for ‖E[I] − b‖²/d, as is its gradient. The plain
  mean((I − b)²) adds the render's variance, which grows as the map gets peakier, so it rose while
  the fit improved (measured: it stopped table-chairs under interior after 100 iterations at
  RMS 11.6; the decorrelated loss ran 300 iterations to RMS 9.0).
- **Renderer**: Mitsuba's ``prb`` integrator (path replay backpropagation) with ``max_depth`` =
  bounces + 1 = 2 (direct light, the experiment's model), emitters hidden; the ``independent``
  sampler, `SPP_PER_ITERATION` samples per pixel per iteration (half in each of the two renders),
  fresh seeds every iteration (2n and 2n + 1 at iteration n).
- **Optimiser**: Adam (``mi.ad.Adam``, Dr.Jit's, default β₁ = 0.9, β₂ = 0.999) with the learning
  rate `LEARNING_RATE` on u — a step of at most about 5% of a texel's radiance per iteration.
- **Stopping**: the iterate at the end of the first iteration past ``budget_s`` (wall clock,
  counted from the start of the fit: scene set-up and the first kernel compilation included) is
  the *budget* result; the same trajectory then runs on to *convergence*: the mean loss over the
  last `WINDOW` iterations improved by less than `RTOL` on the mean over the `WINDOW` before, or
  ``max_iter`` iterations.

Without an automatic-differentiation variant of Mitsuba (``*_ad_*``) the peer is unavailable;
`peer_status` says why.
"""

import time
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "ENVMAP_WIDTH",
    "ENVMAP_ROWS",
    "SPP_PER_ITERATION",
    "LEARNING_RATE",
    "WINDOW",
    "RTOL",
    "EnvmapFit",
    "PeerResult",
    "peer_status",
    "fit_envmap",
]

ENVMAP_WIDTH = 64  # columns of the fitted map (a 64 × 32 equirectangular map)
ENVMAP_ROWS = ENVMAP_WIDTH // 2 + 1  # Mitsuba's rows sit on θ = π r/(rows − 1): 33, row 16 on the horizon
SPP_PER_ITERATION = 8  # samples per pixel per iteration, over its two renders (independent sampler)
LEARNING_RATE = 0.05  # Adam's step on u = log(L / L0): a relative change of a texel's radiance
WINDOW = 50  # iterations per window of the stopping rule (the loss of one iteration is noisy)
RTOL = 0.02  # stop when the windowed mean loss improved by less than 2%
_INIT_SEED = 2**31 - 1  # seed of the render that sets L0 (iteration n uses seeds 2n and 2n + 1)


@dataclass
class EnvmapFit:
    """One state of the optimisation.

    Attributes
    ----------
    bitmap : (ENVMAP_ROWS, ENVMAP_WIDTH) float32
        Gray radiance in Mitsuba's envmap layout (W/m²/sr, the probe's units); zero below the horizon.
    iterations : int
        Adam steps taken.
    wall_s : float
        Wall-clock seconds from the start of the fit to this state.
    loss : float
        Mean relative loss over the last `WINDOW` iterations (or fewer, early on).
    stop : str
        Why this state was taken: "budget", "converged", "iteration cap", or one of the last two
        followed by " before the budget".
    """

    bitmap: np.ndarray
    iterations: int
    wall_s: float
    loss: float
    stop: str

    @property
    def rgb(self):
        """(ENVMAP_ROWS, ENVMAP_WIDTH, 3) float32: the gray map repeated to RGB.

        For ``render_mitsuba(envmap_bitmap=...)``.
        """
        return np.repeat(self.bitmap[..., None], 3, axis=2)


@dataclass
class PeerResult:
    """The budget and converged states of one fit, the start level and the loss per iteration."""

    budget: EnvmapFit
    converged: EnvmapFit
    initial_level: float
    losses: list = field(repr=False)


def peer_status():
    """(variant, None) when Mitsuba can differentiate here, else (None, reason)."""
    try:
        from ..reference import mitsuba_variant

        variant = mitsuba_variant()
    except Exception as exc:  # ImportError when not installed; anything else when no variant works
        return None, f"Mitsuba unavailable ({type(exc).__name__}: {exc})"
    if "_ad_" not in variant:
        return (
            None,
            f"the Mitsuba variant in use, {variant}, has no automatic differentiation (an *_ad_* variant is needed)",
        )
    return variant, None


def _data_index(mi):
    """Flat texel index (into the (ENVMAP_ROWS, ENVMAP_WIDTH) map) of each entry of Mitsuba's envmap ``data``.

    Mitsuba pads the bitmap it stores (3.9: one wrapped column on each side); loading a bitmap
    whose values are the texel indices and reading ``data`` back gives that layout exactly,
    whatever the version. Returns (UInt32 of data's size, data's shape).
    """
    index = np.arange(ENVMAP_ROWS * ENVMAP_WIDTH, dtype=np.float32).reshape(ENVMAP_ROWS, ENVMAP_WIDTH)
    emitter = mi.load_dict({"type": "envmap", "bitmap": mi.Bitmap(np.repeat(index[..., None], 3, axis=2))})
    data = np.asarray(mi.traverse(emitter)["data"])
    return mi.UInt32(np.rint(data).astype(np.uint32).ravel()), data.shape


def fit_envmap(scene, pixel_index, image, *, budget_s, max_iter, bounces=1, log=None, log_every=100):
    """Fit a gray 64 × 32 environment map to ``image`` by Adam through Mitsuba's differentiable renderer.

    Parameters
    ----------
    scene : Scene
        Geometry, albedo and camera (rendered exactly as `sparselight.reference` renders the truth).
    pixel_index : (d,) int
        Flat (row-major) indices of the geometry pixels in the H × W image (``Transport.pixel_index``).
    image : (d,) array_like
        Gray radiance of those pixels (the image the methods fit).
    budget_s : float
        Wall-clock budget (s) of the budget result.
    max_iter : int
        Iteration cap of the run to convergence.
    bounces : int, default=1
        Surface interactions per path (1: direct light).
    log : callable, optional
        Receives a progress line every ``log_every`` iterations.

    Returns
    -------
    PeerResult

    Raises
    ------
    RuntimeError
        When no automatic-differentiation variant of Mitsuba is in use (`peer_status`).
    ValueError
        When ``image`` does not match ``pixel_index`` or ``max_iter`` is not a positive integer.
    """
    t0 = time.perf_counter()
    b = np.asarray(image, dtype=np.float64)
    if b.shape != (len(pixel_index),) or not np.all(np.isfinite(b)):
        raise ValueError(
            f"image must hold one finite value per geometry pixel, shape ({len(pixel_index)},); got {b.shape}"
        )
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
        raise ValueError(f"max_iter must be an integer >= 1; got {max_iter!r}")
    variant, why_not = peer_status()
    if variant is None:
        raise RuntimeError(f"the differentiable-rendering peer is unavailable: {why_not}")
    import drjit as dr
    import mitsuba as mi

    from ..reference import mitsuba_scene_dict

    n_texels = ENVMAP_ROWS * ENVMAP_WIDTH
    upper = np.zeros((ENVMAP_ROWS, ENVMAP_WIDTH), dtype=np.float32)
    upper[: ENVMAP_ROWS // 2 + 1] = 1.0  # rows 0..16: θ ≤ π/2
    doc = mitsuba_scene_dict(
        scene,
        envmap_bitmap=np.repeat(upper[..., None], 3, axis=2),
        bounces=bounces,
        spp=SPP_PER_ITERATION,
        sampler="independent",
    )
    doc["integrator"] = {
        **doc["integrator"],
        "type": "prb",
    }  # the truth's max_depth and hidden emitters, differentiable
    mscene = mi.load_dict(doc)
    params = mi.traverse(mscene)
    index, data_shape = _data_index(mi)
    pixels = mi.UInt32(np.asarray(pixel_index, dtype=np.uint32))
    target = mi.Float(b.astype(np.float32))
    mean_square = max(float(np.mean(b**2)), 1e-300)
    upper_t = mi.TensorXf(upper)
    pole = mi.Bool(np.arange(n_texels) < ENVMAP_WIDTH)  # row 0: θ = 0
    ring = mi.UInt32(np.arange(ENVMAP_WIDTH, 2 * ENVMAP_WIDTH, dtype=np.uint32))  # row 1

    def set_map(radiance):
        params["envmap.data"] = mi.TensorXf(dr.gather(mi.Float, radiance.array, index), shape=data_shape)
        params.update()

    def render_pixels(seed, spp):
        gray = dr.mean(mi.render(mscene, params, spp=spp, seed=seed), axis=2)  # (H, W): mean of RGB
        return dr.gather(mi.Float, gray.array, pixels)

    # Start: the uniform sky whose render has the image's mean level
    set_map(upper_t)
    level = float(b.mean()) / max(float(np.mean(np.asarray(render_pixels(_INIT_SEED, SPP_PER_ITERATION)))), 1e-30)
    opt = mi.ad.Adam(lr=LEARNING_RATE)
    opt["u"] = mi.TensorXf(np.zeros((ENVMAP_ROWS, ENVMAP_WIDTH), dtype=np.float32))

    def radiance():
        free = (level * dr.exp(opt["u"]) * upper_t).array
        # Row 0 is one direction, the zenith, sampled 64 times: one value, the mean of the ring
        # below. (Free, its samples drift: Mitsuba's envmap sampling weights row 0 by sin 0 = 0, so
        # a bright zenith is seldom sampled and its noise is heavy-tailed; measured: one zenith
        # sample reached 7500 L0, and the RMS 55.)
        return mi.TensorXf(
            dr.select(pole, dr.mean(dr.gather(mi.Float, free, ring)), free), shape=(ENVMAP_ROWS, ENVMAP_WIDTH)
        )

    def state(stop):
        return EnvmapFit(
            np.asarray(radiance(), dtype=np.float32),
            len(losses),
            time.perf_counter() - t0,
            float(np.mean(losses[-WINDOW:])),
            stop,
        )

    def windows_flat():  # the stopping rule, checked at the end of each window
        n = len(losses)
        if n < 2 * WINDOW or n % WINDOW:
            return False
        before, last = np.mean(losses[-2 * WINDOW : -WINDOW]), np.mean(losses[-WINDOW:])
        return before - last < RTOL * before

    losses, budget = [], None
    half = SPP_PER_ITERATION // 2
    while True:
        n = len(losses)
        set_map(radiance())
        # decorrelated squared error: two independent renders, unbiased for ‖E[I] − b‖² / d
        loss = dr.mean((render_pixels(2 * n, half) - target) * (render_pixels(2 * n + 1, half) - target)) / mean_square
        dr.backward(loss)
        opt.step()
        losses.append(float(loss[0]))
        if log is not None and len(losses) % log_every == 0:
            log(f"iteration {len(losses)}, {time.perf_counter() - t0:.1f} s, loss {np.mean(losses[-WINDOW:]):.4g}")
        converged = windows_flat()
        if converged or len(losses) >= max_iter:
            final = state("converged" if converged else "iteration cap")
            if budget is None:
                budget = EnvmapFit(
                    final.bitmap, final.iterations, final.wall_s, final.loss, f"{final.stop} before the budget"
                )
            return PeerResult(budget, final, level, losses)
        if budget is None and time.perf_counter() - t0 >= budget_s:
            budget = state("budget")
