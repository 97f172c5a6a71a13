"""Rendering a `Lighting` on a scene without the fitting grid (DESIGN.md §9): what every image of a lighting is.

A transport (`sparselight.transport`) is what the methods fit: N directional cells, the smooth
part of a lighting seen through them, a probe's light snapped to a cell. An *image* of a lighting
is rendered here instead, from the lighting itself, on the scene's own geometry:

    I_p = 1/S Σ_s ρ_s/π · E_s,    E_s = Σ_k E_k max(0, n_s·ω_k) V(x_s, ω_k) + ∫_{H⁺} L_sh(ω) (n_s·ω)⁺ V(x_s, ω) dω

over the S sub-pixel samples s of pixel p (`transport._embree.primary_samples`: stratum centres,
a box filter; the camera ray's first hit x_s, its geometric normal n_s turned toward the camera;
a miss contributes 0). ρ_s is the albedo of the face hit: per channel for an RGB lighting (exact
where a pixel straddles objects of different colour, which a transport's chroma is not), the gray
albedo (mean of RGB) for a one-channel lighting, as in the transport.

- **Sub-pixel samples.** Every pixel first gets S = ``spp`` samples. Where they disagree — a hit
  and a miss, normals, albedo, depth, or the sources' light (a shadow boundary) differing within
  the pixel, or a step rather than a ramp in any of those between the pixel and its row or
  column neighbours (`_edges`; the detector is `transport._edges`, shared with the transport) —
  the pixel is rendered again with S = ``edge_spp`` samples (adaptive anti-aliasing), and only
  as far as it has to be:

  - a pixel refined for its geometry, within it or across to a neighbour (`_edges`), is
    rendered again under the whole lighting; one refined for its sources' light alone keeps the
    sky and the sampled sources of its base samples, which are smooth over it and integrated there
    as in any other pixel: its exact sources are rendered again, and its base value less theirs
    is added;
  - at either, an exact source k is traced again only where its shadow may cross the pixel. V_k
    keeps the base samples' value, 1 or 0, where every base sample of the pixel that faces ω_k
    agrees on it and no facing base sample of its four neighbours contradicts it
    (`_known_visibility`); max(0, n·ω_k) is still evaluated at every finer sample, so the pixel
    is its value at ``edge_spp`` samples wherever V_k is constant over it. A boundary narrower
    than the base samples' spacing can pass unseen, as in a pixel that is not refined at all. The
    shadow rays left are traced in batches of (sample, source) pairs (`_traced_pairs`).
- **Sources** are traced at their own directions (`transport._embree.trace_sources`): one shadow
  ray per sample and source; no noise, no cell. A lighting with more than 5B sources above the
  horizon, B = R/S the sky rays per base sample (16 at draft, 32 at default and final), would cost
  more than five times its sky. Its strongest sources are traced so until the rest hold at most
  1/8 of Σ_k Σ_c |E_k,c| (at least B and at most 4B of them; `_split_sources`), and the other K′
  are *sampled by importance*, p_k ∝ Σ_c |E_k,c|, with as many rays as the sky, max(1, R/S′) per
  sample at S′ samples, so R per pixel in either pass:

      E_s ≈ (1/R′) Σ_r (E_{k_r}/p_{k_r}) max(0, n_s·ω_{k_r}) V(x_s, ω_{k_r}),    k_r = F⁻¹(u_r),

  F the cumulative p over the K′ sources in a serpentine order over the hemisphere
  (`_serpentine`), u_r the pixel's R stratified points (1/R apart, a Cranley–Patterson rotation
  per pixel from a third stream of ``seed``). A pixel's rays then visit runs of neighbouring
  sources, so that the estimate is a stratified integral over the hemisphere, unbiased
  (``tests/test_render.py``). The detector below sees the traced sources only. Measured
  2026-12-24 (load average 4-6, other jobs, so times are upper bounds), against the same lighting
  with every source traced: the paper method's lighting of the demo (175 sources; 49 traced) on
  the teacup at 128², default, 0.18 and 0.38 RMS for two seeds, 32-55 s against 92 s; its lighting
  of table-chairs under interior (100 sources; 64 traced) at 64², draft, 14.9 RMS from Mitsuba
  against 14.8 traced (results §11.1).
- **The harmonic part** L_sh(ω) = Σ_j sh_j Y_j(ω), which lights only the upper hemisphere
  (DESIGN.md §1), is integrated per sample by R rays. In the frame (t, b, n_s) with b
  horizontal, ω = sin θ′ (cos φ′ t + sin φ′ b) + cos θ′ n_s is above the horizon for
  |φ′| < h(θ′) = arccos(−n_z cos θ′ / (s sin θ′)), s = |n_s × ẑ|. A point u ∈ [0, 1)² gives
  sin² θ′ = u₁ (cosine-weighted about n_s) and φ′ = h(θ′)(2u₂ − 1), so every ray is above the
  horizon and

      E_sh,s ≈ (1/R) Σ_r h(θ′_r) · L_sh(ω_r) · V(x_s, ω_r),

  since ∫_{H⁺} L (n·ω)⁺ V dω = ∫₀^{π/2} ∫_{−h}^{h} L V sin θ′ cos θ′ dφ′ dθ′ = ∫∫ h L V du₁ du₂
  (with h = π the familiar (π/R) Σ L V of cosine-weighted sampling). The M = S·R rays of a pixel
  use the M points of one rank-1 lattice u_i = ((i + ½)/M, frac(i/φ)) (φ the golden ratio),
  shifted by a Cranley–Patterson rotation Δ_p ~ U[0, 1)² drawn per pixel from ``seed``
  (Cranley & Patterson 1976, SIAM J. Numer. Anal. 13(6)); sample s takes the points
  i ≡ rank(s) (mod S), rank by the base-2 radical inverse, so that the samples on one side of an
  edge still hold points spread over the whole lattice. A pixel's samples see nearly the same
  sky, so the pixel integrates with all M points: M (``rays``) is what sets the noise.

**Bias: none beyond the geometry.** A rotated lattice point is uniform on the square, so each ray
is an unbiased estimate of its sample's integral for every seed-independent scene, traced sources
are exact and sampled ones unbiased (``tests/test_render.py`` checks means over seeds against closed
forms and the transport). What remains is
the camera's: each pixel's box-filter integral is the mean over its stratum centres (the midpoint
rule), which aliases where an edge falls between samples and the detector above does not see
it, and rays are float32, offset 1e-5 × the scene diagonal off their surface.

**Noise** is the sky's and the sampled sources' only. The sky's: none under a constant sky on an
unoccluded horizontal surface (every ray carries the same radiance), largest where visibility cuts a
shading point's hemisphere, and falling about as M^−0.7 (teacup, 128², 16 spp: 0.85, 0.52, 0.32,
0.20 RMS on the 255 scale for M = 128, 256, 512, 1024). Each preset's noise (RMS over pixels of the
standard deviation over seeds), time and error against Mitsuba are in `QUALITY`, measured by
``benchmarks/bench_render.py``.

**Interreflections** (``bounces`` K > 1; DESIGN.md §9). All of the above is the direct light,
K = 1, and K = 1 is exactly that image. For K > 1 the light reflected up to K − 1 times off the
scene's Lambertian surfaces is added by the surface cache of the K-bounce fitting transport
(`sparselight.transport._bounce`: estimator, bias and noise there). Its operator is built by
`build_bounce` on the scene's camera rays at the preset's base ``spp`` (indirect light is smooth:
the edge samples would add nothing but cost), with ``BounceSettings(pixel_rays=bounce_rays,
seed=seed)`` (`QUALITY`); it is applied to this lighting's own direct irradiance at its M cache
points c,

    E₀(c) = Σ_k E_k max(0, n_c·ω_k) V(x_c, ω_k) + ∫_{H⁺} L_sh(ω) (n_c·ω)⁺ V(x_c, ω) dω,

the sources traced and the sky integrated as for a sub-pixel sample above (R/S lattice rays per
point, one sample's share, and its own Cranley–Patterson rotations), and
`BounceOperator.indirect_channels` adds P Σ_{j=0}^{K−2} Gʲ E₀ to each pixel. E₀ is an irradiance
(W m⁻² for a lighting in W m⁻² sr⁻¹), and the final gather P carries the pixel's ρ_s/π and the
albedo of the surface each gather ray hits, so the sum is a radiance in the direct image's units:
a unit source at a grid direction ω_k renders column k of ``build_transport(scene, spp=spp,
bounces=K)`` — its interreflected part exactly at the draft preset, whose spp and gather rays
are the fitting transport's defaults (``tests/test_render_bounces.py``, which also checks the open
sphere's bounce series under a source and a sky). An RGB lighting bounces each channel through
that channel's albedos (exact colour bleeding); a one-channel lighting on a coloured scene gets
the channel mean, as T_K does.

- *Bias*: the cache's (its interpolation, E read at the nearest cache point, and gather hits that
  find no cache point: `sparselight.transport._bounce`); the cache points' sky is unbiased.
- *Noise*: frozen per seed (one pattern for the whole image, not per-pixel flicker), mostly the
  final gather's ``bounce_rays`` per pixel (`QUALITY`). Two scenes (`sparselight.insertion`'s R₀
  and R₁) get different caches, hence different patterns.
- *Cost*: the operator's rays, S·d·min(K − 1, 2) pilot, S·d·⌈``bounce_rays``/S⌉ final-gather and
  64·M cache-gather intersections (M = clip(d, 4096, 131072)); then M shadow rays per traced source,
  M·R/S for the sampled sources and M·R/S sky rays for E₀; and per channel K − 2
  sparse products with G and one with P. The operator is kept in this process, for the last
  `_OPERATORS_KEPT` (scene, spp, K, settings), so that another lighting on the same scene reuses it;
  it is not written to the transport's disk cache.

Measured (``benchmarks/bench_render.py --size 64 --scenes table-chairs --probes --time-size 0
--mitsuba-spp 1024 --seeds 3 --bounces K``; sun and sky; load average ~7 on two cores, other
agents' jobs; best of 3 seeds, 2 threads): RMS against Mitsuba at the same K, noise, seconds

    preset    K = 1                  K = 3
    draft     3.99, 2.27, 0.34 s     5.63, 3.52, 1.85 s
    default   1.17, 0.64, 2.37 s     2.70, 1.52, 4.08 s
    final     0.96, 0.28, 6.77 s     2.24, 0.86, 12.8 s

(the K = 3 fitting transport, N = 977, spp 4, seen through its cells: 7.03).
``benchmarks/bench_reference_agreement.py --render-quality`` compares it on probes as well.

Embree calls are batched (`_RAYS_PER_BATCH` sky rays, or one block of sources over all samples)
over `transport._embree.THREADS` threads with one BLAS thread; rays are float32, as Embree's.
"""

import threading
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np

from ._threads import one_blas_thread
from .errors import InputError
from .sphere import _legendre_norm, sh_count
from .transport._bounce import BounceSettings, build_bounce, check_bounces
from .transport._edges import EDGE_SHADING, GEOMETRY_FEATURES, geometry_stats, geometry_tolerances, refine
from .transport._embree import THREADS, EmbreeTracer, primary_samples, trace_sources

__all__ = ["render_lighting", "QUALITY", "DEFAULT_QUALITY", "quality_help"]

# Presets (spp sub-pixel samples, R sky rays per pixel, edge_spp where a pixel's samples disagree).
# Measured by ``benchmarks/bench_render.py --cache DIR`` (2026-12-25, llvm_ad_rgb, load average
# 0.6-2.8 on two cores): the 15 cases are the five builtin scenes at 128², each under a sun and sky
# and the two lightings `sparse` recovers (at its default N = 1500) from the bundled probes.
# ``error`` is the mean RMS (255 scale) against Mitsuba (2 × 4096 spp; its own noise 0.08-0.73,
# which the RMS includes) and ``worst`` the largest, ``noise`` the mean RMS of the std over 4 seeds.
# ``seconds`` is the mean wall time at 128² over the same 15 cases and ``seconds_512`` the time at
# 512² on table-chairs, sun and sky / sparse's lighting of pedestrian_overpass, timed on an
# otherwise idle machine (``bench_render.py --time-only --seeds 3 --repeat 2``, best of each).
# The grid (`Lighting.render_on_grid`, N = 977, spp 4) measured 2.95 mean, 5.64 worst. ``bounce_rays``:
# final-gather rays per pixel of the interreflections (``BounceSettings.pixel_rays``; draft's is the
# fitting transport's): on table-chairs at 64², K = 3, sun and sky, 16/256 spp, the image's noise was
# 3.6, 1.5 and 0.9 RMS for 64, 256 and 1024 at 3.0, 4.1 and 7.9 s (``bench_render.py --bounces 3``).
QUALITY = {
    "draft": {
        "spp": 4,
        "edge_spp": 16,
        "rays": 64,
        "bounce_rays": 64,
        "error": 1.63,
        "worst": 3.08,
        "noise": 1.05,
        "seconds": 0.32,
        "seconds_512": (2.8, 3.8),
    },
    "default": {
        "spp": 16,
        "edge_spp": 256,
        "rays": 512,
        "bounce_rays": 256,
        "error": 0.50,
        "worst": 0.84,
        "noise": 0.26,
        "seconds": 2.11,
        "seconds_512": (18.7, 26.7),
    },
    "final": {
        "spp": 64,
        "edge_spp": 1024,
        "rays": 2048,
        "bounce_rays": 1024,
        "error": 0.39,
        "worst": 0.76,
        "noise": 0.10,
        "seconds": 7.86,
        "seconds_512": (70.6, 90.0),
    },
}
DEFAULT_QUALITY = "default"

_QUADRATURE = 32  # Gauss–Legendre nodes per segment of θ′ for the unoccluded irradiance E₀
_QUADRATURE_VALUES = 1 << 22  # SH values per batch of normals there
_GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0  # 1/φ, the Fibonacci lattice's second coordinate step
_VERTICAL = 1e-7  # a normal this close to ±z has no horizontal direction of its own
_TFAR = np.float32(1e37)  # sky rays run to infinity
_RAYS_PER_BATCH = 1 << 18  # sky rays per Embree call: ~6 MB of float32 rays, large enough to amortise the call
# Many sources (`_split_sources`): the traced ones hold all but this share of the light, within
# `_EXACT_BUDGETS` sky budgets of rays per sample.
_SAMPLED_SHARE = 1.0 / 8.0
_EXACT_BUDGETS = 4
_SOURCE_BYTES = 64 << 20  # float32 per-sample shadow terms of one block of sources
_SAMPLES_PER_BLOCK = 1 << 20  # sub-pixel samples shaded at a time (~0.3 GB of them and their rays' temporaries)
# Interreflections (bounces > 1): the operators of the last few scenes, kept in this process (not on
# disk), keyed by (scene content hash, spp, K, BounceSettings): a few MB each, several seconds to trace.
_OPERATORS = OrderedDict()
_OPERATORS_KEPT = 4
_OPERATORS_LOCK = threading.Lock()


def quality_help():
    """One line per preset for ``--help``: samples, rays and what was measured."""
    parts = []
    for name, q in QUALITY.items():
        measured = (
            f": {q['error']:.2f} RMS from Mitsuba (worst {q['worst']:.2f}), noise {q['noise']:.2f}, "
            f"{q['seconds']:.1f} s at 128² on 2 idle cores"
        )
        parts.append(
            f"{name} ({q['spp']} spp, {q['edge_spp']} at edges, {q['rays']} sky rays per pixel, {q['bounce_rays']} "
            f"gather rays with bounces{measured})"
        )
    return "; ".join(parts)


def _preset(quality):
    if quality not in QUALITY:
        raise InputError(f"quality must be one of {', '.join(QUALITY)}; got {quality!r}")
    q = QUALITY[quality]
    if q["rays"] % q["edge_spp"] or q["edge_spp"] % q["spp"]:
        raise ValueError(f"quality {quality!r}: spp must divide edge_spp and edge_spp the rays per pixel; got {q}")
    return q["spp"], q["edge_spp"], q["rays"]


def _lattice(n):
    """The n points of the rank-1 Fibonacci lattice on [0, 1)², (n, 2) float64."""
    i = np.arange(n, dtype=np.float64)
    return np.stack([(i + 0.5) / n, np.mod(i * _GOLDEN, 1.0)], axis=1)


def _sample_points(spp, rays):
    """(spp, rays, 2) float32: the points of one pixel's spp·rays-point lattice that each of its samples takes.

    Row s (sample s of the pixel) holds the points k = rank(s) + spp·r, r < rays (`_lattice`,
    `_radical_inverse_ranks`).
    """
    points = _lattice(spp * rays).reshape(rays, spp, 2).transpose(1, 0, 2).astype(np.float32)  # [k, r]: point k + spp·r
    return points[_radical_inverse_ranks(spp)]


def _radical_inverse_ranks(n):
    """(n,) int: the rank of each k < n by its base-2 radical inverse (the bit reversal of k when n is a power of 2).

    Sample k of a pixel (its strata in row-major order) takes the lattice points i ≡ rank(k) (mod n):
    strata that are near each other, such as the ones on one side of an edge, then hold points
    spread over the whole lattice instead of a run of neighbouring ones.
    """
    k = np.arange(n)
    inverse = np.zeros(n)
    base, digits = 0.5, k.copy()
    while np.any(digits):
        inverse += base * (digits & 1)
        digits >>= 1
        base /= 2
    return np.argsort(np.argsort(inverse, kind="stable"))


def _tangents(normal):
    """Unit tangents t, b (n, 3) float32 of unit normals (n, 3): b horizontal, t with t_z = sin of n's tilt ≥ 0.

    For n = (n_x, n_y, n_z) with s = √(n_x² + n_y²) > 0: b = (−n_y, n_x, 0)/s and
    t = (−n_z n_x/s, −n_z n_y/s, s), so that a direction sin θ′ (cos φ′ t + sin φ′ b) + cos θ′ n has
    height s sin θ′ cos φ′ + n_z cos θ′. A vertical normal (s < 1e-7) gets t = x̂, b = ŷ.
    """
    x, y, z = normal[:, 0], normal[:, 1], normal[:, 2]
    s = np.sqrt(x * x + y * y)
    tilted = s > _VERTICAL
    inv = np.divide(1.0, s, out=np.zeros_like(s), where=tilted)
    one, zero = np.ones_like(s), np.zeros_like(s)
    b = np.stack([np.where(tilted, -y * inv, zero), np.where(tilted, x * inv, one), zero], axis=1)
    t = np.stack(
        [np.where(tilted, -z * x * inv, one), np.where(tilted, -z * y * inv, zero), np.where(tilted, s, zero)], axis=1
    )
    return t, b, np.where(tilted, s, zero)


def _sh_radiance(order, omega, sh):
    """Σ_j sh[c, j] Y_j(ω): (n, C) float32 for unit directions (n, 3) float32 and coefficients (C, J).

    The real SH of `sparselight.sphere.real_sh`, evaluated without trigonometry by the Cartesian
    recurrences (Sloan 2013, "Efficient spherical harmonic evaluation", JCGT 2(2)):
    sin^m θ · (cos mφ, sin mφ) = (Re, Im) (x + iy)^m, and P_l^m(z)/sin^m θ by the usual recurrence in l.
    """
    x, y, z = omega[:, 0], omega[:, 1], omega[:, 2]
    K = _legendre_norm(order)
    Y = np.empty((sh_count(order), len(omega)), dtype=np.float32)  # one contiguous row per harmonic
    cos_m, sin_m = np.ones_like(x), np.zeros_like(x)  # Re, Im of (x + iy)^m
    for m in range(order + 1):
        if m:
            cos_m, sin_m = x * cos_m - y * sin_m, x * sin_m + y * cos_m
        p_prev, p = None, np.full_like(z, float(np.prod(np.arange(1, 2 * m, 2))))  # P_m^m / sin^m θ = (2m − 1)!!
        for deg in range(m, order + 1):
            if deg == m + 1:
                p_prev, p = p, (2 * m + 1) * z * p
            elif deg > m + 1:
                p_prev, p = p, ((2 * deg - 1) * z * p - (deg + m - 1) * p_prev) / (deg - m)
            j = deg * deg + deg  # the index of Y_deg,0
            if m == 0:
                np.multiply(p, K[deg, 0], out=Y[j])
            else:
                np.multiply(cos_m * p, np.sqrt(2.0) * K[deg, m], out=Y[j + m])
                np.multiply(sin_m * p, np.sqrt(2.0) * K[deg, m], out=Y[j - m])
    return (sh.astype(np.float32) @ Y).T


def _unoccluded_irradiance(normals, sh):
    """E₀(n) = ∫_{H⁺} L_sh(ω) (n·ω)⁺ dω for unit normals (K, 3) float64: (K, C) float64.

    In the frame of `_tangents`, E₀ = ∫₀^{π/2} sin θ′ cos θ′ ∫_{−h(θ′)}^{h(θ′)} L dφ′ dθ′ (module
    docstring). For fixed θ′, L is a trigonometric polynomial of degree ≤ L_max in φ′: its Fourier
    coefficients come exactly from 2 L_max + 1 equispaced azimuths, and its integral over
    [−h, h] is 2h a₀ + Σ_m 2 a_m sin(m h)/m. The θ′ integral is Gauss–Legendre (`_QUADRATURE`
    nodes) on [0, θ*] and [θ*, π/2], θ* = arcsin |n_z| where the horizon starts to cut the arc
    (h = π before it for n_z > 0, h = 0 for n_z < 0); the second with θ′ = θ* + (π/2 − θ*) t², since
    h has a square-root edge at θ*. Accurate to ~1e-7 of E₀ (``tests/test_render.py``).
    """
    order = int(round(np.sqrt(sh.shape[1]))) - 1
    n_phi = 2 * order + 1
    phi = 2.0 * np.pi * np.arange(n_phi) / n_phi
    x, w = np.polynomial.legendre.leggauss(_QUADRATURE)
    x, w = (x + 1.0) / 2.0, w / 2.0  # on [0, 1]
    out = np.zeros((len(normals), sh.shape[0]))
    per_batch = max(1, _QUADRATURE_VALUES // (2 * _QUADRATURE * n_phi * sh.shape[1]))
    for start in range(0, len(normals), per_batch):
        n = normals[start : start + per_batch]
        t, b, s = _tangents(n)
        nz = n[:, 2:3]
        star = np.arcsin(np.clip(np.abs(nz), 0.0, 1.0))  # (k, 1)
        full = np.where(nz > 0, star * x, 0.0)  # θ′ on [0, θ*], where the whole arc is above the horizon
        part = star + (np.pi / 2 - star) * x**2
        theta = np.concatenate([full, part], axis=1)  # (k, 2Q)
        dtheta = np.concatenate([np.where(nz > 0, star, 0.0) * w, (np.pi / 2 - star) * 2 * x * w], axis=1)
        sin_t, cos_t = np.sin(theta), np.cos(theta)
        num, den = -nz * cos_t, s[:, None] * sin_t
        c = np.divide(num, den, out=np.where(num > 0, 2.0, -2.0), where=den > 0)
        half = np.concatenate([np.full(full.shape, np.pi), np.arccos(np.clip(c[:, _QUADRATURE:], -1.0, 1.0))], axis=1)
        around = np.cos(phi)[:, None] * t[:, None, None] + np.sin(phi)[:, None] * b[:, None, None]  # (k, 1, P, 3)
        omega = sin_t[..., None, None] * around + cos_t[..., None, None] * n[:, None, None]  # (k, 2Q, P, 3)
        L = _sh_radiance(order, omega.reshape(-1, 3).astype(np.float32), sh).astype(np.float64)
        L = L.reshape(omega.shape[:3] + (-1,))  # (k, 2Q, P, C)
        arc = 2 * half[..., None] * L.mean(axis=2)  # the constant term over [−h, h]
        for m in range(1, order + 1):
            a_m = (2.0 / n_phi) * np.tensordot(L, np.cos(m * phi), axes=([2], [0]))
            arc += a_m * (2.0 * np.sin(m * half) / m)[..., None]
        out[start : start + per_batch] = np.einsum("kq,kqc->kc", sin_t * cos_t * dtheta, arc)
    return out


def _sky_irradiance(tracer, origin, normal, unoccluded, shift, slot, sh, rays, spp, progress_bar):
    """E_sh per sample (n, C) float64: its unoccluded value less the lattice estimate of what is blocked.

    ``unoccluded`` (n, C) is E₀(n_s) (`_unoccluded_irradiance`), ``shift`` (n, 2) the
    Cranley–Patterson rotation of each sample's pixel, ``slot`` (n,) the sample's index s within
    its pixel (module docstring).
    """
    n = len(origin)
    order = int(round(np.sqrt(sh.shape[1]))) - 1
    points = _sample_points(spp, rays)
    shift = shift.astype(np.float32)
    out = np.zeros((n, sh.shape[0]))

    def batch(start, stop):
        u = points[slot[start:stop]] + shift[start:stop, None, :]  # (b, R, 2), each in [0, 2)
        u -= u >= 1.0  # the rotation, mod 1
        nrm = normal[start:stop]
        t, b, tilt = _tangents(nrm)
        sin_t = np.sqrt(u[..., 0])  # sin² θ′ = u₁: cosine-weighted polar angle about n
        cos_t = np.sqrt(1.0 - u[..., 0])
        # the azimuths φ′ about n with ω_z > 0 are |φ′| < h = arccos(−n_z cos θ′ / (s sin θ′))
        num, den = -nrm[:, 2:3] * cos_t, tilt[:, None] * sin_t
        c = np.divide(num, den, out=np.where(num > 0, np.float32(2), np.float32(-2)), where=den > 0)
        half = np.arccos(np.clip(c, -1.0, 1.0))  # (b, R) in [0, π]
        phi = half * (2.0 * u[..., 1] - 1.0)
        a, bb = sin_t * np.cos(phi), sin_t * np.sin(phi)
        omega = np.empty(u.shape[:2] + (3,), dtype=np.float32)
        for k in range(3):
            omega[..., k] = a * t[:, None, k] + bb * b[:, None, k] + cos_t * nrm[:, None, k]
        omega = omega.reshape(-1, 3)
        # rays with no azimuth above the horizon (h = 0) get tfar < tnear: Embree skips them
        tfar = np.where(half.ravel() > 0, _TFAR, -_TFAR).astype(np.float32)
        free = tracer.occlusion_mask(np.repeat(origin[start:stop], rays, axis=0), omega, tfar) == -1
        weight = (half.ravel() * ~free).reshape(stop - start, 1, rays)  # h · (1 − V): the blocked rays' weight
        radiance = _sh_radiance(order, omega, sh).reshape(stop - start, rays, -1)
        out[start:stop] = unoccluded[start:stop] - np.matmul(weight, radiance)[:, 0] / rays

    _in_batches(n, rays, batch, progress_bar)
    return out


class _Sources(NamedTuple):
    """A lighting's sources above the horizon (DESIGN.md §1), split for the renderer (module docstring).

    ``exact`` (K₁, 3) unit directions and ``exact_irradiance`` (K₁, C): traced one shadow ray per
    point and source. ``sampled`` (K₂, 3), ``weight`` (K₂, C) = E_k / p_k and ``cdf`` (K₂,), the
    cumulative p_k ∝ Σ_c |E_k,c| ending at 1: estimated by `_sampled_source_irradiance`.
    """

    exact: np.ndarray
    exact_irradiance: np.ndarray
    sampled: np.ndarray
    weight: np.ndarray
    cdf: np.ndarray


def _split_sources(lighting, budget):
    """`_Sources` of ``lighting`` for ``budget`` shadow rays per point (a pixel's sky rays per sample).

    The strongest sources (by Σ_c |E_k,c|) are exact until the rest hold at most `_SAMPLED_SHARE`
    of the strength, with at least ``budget`` and at most `_EXACT_BUDGETS` · ``budget`` of them; the
    rest are sampled by importance with another ``budget`` rays per point. K ≤ (`_EXACT_BUDGETS` +
    1) · budget sources above the horizon are all exact: no more rays than the split could cost.
    """
    up = lighting.directions[:, 2] > 0
    directions, irradiance = lighting.directions[up], lighting.irradiance[up]
    strength = np.abs(irradiance).sum(axis=1)
    keep = np.flatnonzero(strength > 0)
    directions, irradiance, strength = directions[keep], irradiance[keep], strength[keep]
    order = np.argsort(-strength, kind="stable")
    if len(directions) <= (_EXACT_BUDGETS + 1) * budget:
        n_exact = len(directions)
    else:
        held = np.cumsum(strength[order]) / strength.sum()
        wanted = int(np.searchsorted(held, 1.0 - _SAMPLED_SHARE)) + 1  # the fewest holding 1 − share
        n_exact = min(max(budget, wanted), _EXACT_BUDGETS * budget)
    exact, rest = order[:n_exact], _serpentine(directions, order[n_exact:])
    p = strength[rest] / strength[rest].sum() if len(rest) else strength[rest]
    cdf = np.cumsum(p)
    if len(cdf):
        cdf[-1] = 1.0
    return _Sources(
        directions[exact],
        irradiance[exact],
        directions[rest],
        irradiance[rest] / np.where(p > 0, p, 1.0)[:, None],
        cdf,
    )


def _serpentine(directions, which):
    """``which`` (K,) reordered so that neighbours in the order are neighbours on the hemisphere.

    b = round(√(πK/8)) bands of equal solid angle (equal steps of ω_z), each about as high as the
    sources' mean spacing √(2π/K), traversed in azimuth, alternately forward and backward. The
    stratified points of `_sampled_source_irradiance` then fall on runs of nearby sources, whose
    cosine and visibility are alike (stratified sampling of the hemisphere rather than of a list).
    """
    bands = max(1, int(round(np.sqrt(np.pi * len(which) / 8.0))))
    d = directions[which]
    band = np.minimum((d[:, 2] * bands).astype(np.int64), bands - 1)
    azimuth = np.arctan2(d[:, 1], d[:, 0])
    return which[np.lexsort((np.where(band % 2, -azimuth, azimuth), band))]


def _source_irradiance(tracer, origin, normal, sources, name, progress_bar, *, lit=False, known=None):
    """Σ_k E_k max(0, n·ω_k) V(x, ω_k) per point (n, C) float64 over the exact `_Sources`, shadow rays in blocks.

    ``lit``: also return, per point and exact source, packed along the sources (`np.packbits`,
    (n, ⌈K₁/8⌉) uint8 each), whether the point receives the source's light (n·ω_k > 0 and V = 1)
    and whether it is not blocked from it (n·ω_k ≤ 0 or V = 1): V where the point faces the source.
    ``known`` = (visible (d, K₁) bool, traced (d, K₁) bool, pixel (n,) int): per pixel, the sources
    whose V is taken as ``visible`` (`_known_visibility`) and those ``traced``; only the latter's
    points that face them get a shadow ray, batched over points and sources.
    """
    n, n_exact = len(origin), len(sources.exact)
    out = np.zeros((n, sources.exact_irradiance.shape[1]))
    received = np.zeros((n, -(-n_exact // 8)), dtype=np.uint8)
    unblocked = np.zeros_like(received)
    block = max(8, _SOURCE_BYTES // (4 * max(n, 1)) // 8 * 8)  # whole bytes of the bits
    unit = {"origin": origin, "normal": normal, "weight": np.ones(n, dtype=np.float32)}
    for start in range(0, n_exact if n else 0, block):
        stop = min(start + block, n_exact)
        directions = sources.exact[start:stop].astype(np.float32)
        cos = normal @ directions.T if lit or known is not None else None  # (n, k)
        if known is None:
            shade = trace_sources(tracer, unit, directions, n, 1, False, name)  # (n, k): max(0, n·ω) V
            progress_bar.update(n * (stop - start))
        else:
            visible, traced, pixel = known
            shade = np.maximum(cos, 0.0)
            shade *= visible[pixel, start:stop]  # a traced point's value is replaced below
            point, source = _traced_pairs(traced[:, start:stop], pixel)

            def batch(first, last, point=point, source=source, cos=cos, shade=shade):
                p, k = point[first:last], source[first:last]
                c = cos[p, k]
                tfar = np.where(c > 0, _TFAR, -_TFAR).astype(np.float32)  # facing away: skipped
                free = tracer.occlusion_mask(origin[p], directions[k], tfar) == -1
                shade[p, k] = np.where(free & (c > 0), c, np.float32(0))

            _in_batches(len(point), 1, batch, progress_bar)
        out += shade @ sources.exact_irradiance[start:stop].astype(np.float32)  # float32: 7× faster, 1e-7
        if lit:
            bytes_ = slice(start // 8, -(-stop // 8))
            received[:, bytes_] = np.packbits(shade > 0, axis=1)
            unblocked[:, bytes_] = np.packbits((shade > 0) | (cos <= 0), axis=1)
    return (out, received, unblocked) if lit else out


def _traced_pairs(traced, pixel):
    """The (point, source) pairs to trace: (point (m,), source (m,)) int, by source, then point.

    ``traced`` (d, k) bool per pixel and source; ``pixel`` (n,) the pixel of each point, sorted.
    """
    counts = np.bincount(pixel, minlength=len(traced))
    starts = np.cumsum(counts) - counts
    source, row = np.nonzero(traced.T)  # by source: a batch's rays share few directions
    lengths = counts[row]
    first = np.cumsum(lengths) - lengths
    point = np.arange(lengths.sum()) + np.repeat(starts[row] - first, lengths)
    return point, np.repeat(source, lengths)


def _sampled_source_irradiance(tracer, origin, normal, sources, shift, slot, rays, spp, progress_bar):
    """The sampled `_Sources`' irradiance per point (n, C) float64: (1/R) Σ_r w_{k_r} max(0, n·ω_{k_r}) V(x, ω_{k_r}).

    ``rays`` R per point; source k_r = F⁻¹(u_r) by the ``cdf`` for the stratified points
    u = frac((rank(s) + spp·r + ½)/(spp·R) + Δ_p) of the pixel's samples (sample s its ``slot``,
    ``shift`` (n,) its pixel's rotation Δ_p): each of the pixel's spp·R points lies in its own
    1/(spp·R) of the cumulative probability, so a source of probability p gets ⌊spp·R·p⌋ or
    ⌈spp·R·p⌉ of the pixel's rays. An unbiased estimate, since each u is uniform on [0, 1).
    """
    n = len(origin)
    out = np.zeros((n, sources.weight.shape[1]))
    if n == 0 or len(sources.sampled) == 0:
        return out
    base = _sample_points(spp, rays)[..., 0]  # (spp, R): (rank(s) + spp·r + ½)/(spp·R)
    directions = sources.sampled.astype(np.float32)

    def batch(start, stop):
        u = base[slot[start:stop]] + shift[start:stop, None]
        u -= np.floor(u)
        k = np.minimum(np.searchsorted(sources.cdf, u.ravel(), side="right"), len(sources.cdf) - 1)
        omega = directions[k]
        cos = np.einsum("ij,ij->i", np.repeat(normal[start:stop], rays, axis=0), omega)
        tfar = np.where(cos > 0, _TFAR, -_TFAR).astype(np.float32)  # rays behind the surface are skipped
        free = tracer.occlusion_mask(np.repeat(origin[start:stop], rays, axis=0), omega, tfar) == -1
        term = (np.maximum(cos, 0.0) * free).reshape(stop - start, rays, 1) * sources.weight[k].reshape(
            stop - start, rays, -1
        )
        out[start:stop] = term.mean(axis=1)

    _in_batches(n, rays, batch, progress_bar)
    return out


def _in_batches(n, rays, batch, progress_bar):
    """``batch(start, stop)`` over [0, n) in runs of `_RAYS_PER_BATCH` rays (``rays`` a point) on `THREADS` threads."""
    per_batch = max(1, _RAYS_PER_BATCH // rays)

    def run(start):
        stop = min(start + per_batch, n)
        batch(start, stop)
        return stop - start

    with ThreadPoolExecutor(THREADS) as pool:
        for done in pool.map(run, range(0, n, per_batch)):
            progress_bar.update(done * rays)


class _PixelStats(NamedTuple):
    """What `_edges` and `_known_visibility` need of the d pixels seen at the base samples.

    ``geometric`` (d,) bool and the first 8 ``features``: `transport._edges.geometry_stats`.
    ``spread`` (d,): the span of the samples' direct (source) radiance, largest over channels; the
    last C features (d, 8 + C) its mean. ``unblocked`` and ``receives`` (d, ⌈K₁/8⌉) uint8, per exact
    source packed (`np.packbits`): no sample of the pixel that faces the source is blocked from it,
    and some sample receives its light.
    """

    geometric: np.ndarray
    spread: np.ndarray
    features: np.ndarray
    unblocked: np.ndarray
    receives: np.ndarray


def _pixel_stats(samples, direct, hit, received, unblocked, spp, eye):
    """`_PixelStats` of d pixels from their samples, direct radiance (d·spp, C), and the bits of the ``hit`` ones."""
    geometric, features = geometry_stats(samples, spp, eye)
    direct = direct.reshape(len(features), spp, -1)
    starts = np.flatnonzero(np.diff(hit // spp, prepend=-1))  # each pixel's first hit sample
    some = received.shape[1] > 0  # (reduceat needs a column)
    return _PixelStats(
        geometric,
        np.ptp(direct, axis=1).max(axis=1),
        np.concatenate([features, direct.mean(axis=1)], axis=1),
        np.bitwise_and.reduceat(unblocked, starts, axis=0) if some else unblocked[starts],
        np.bitwise_or.reduceat(received, starts, axis=0) if some else received[starts],
    )


def _edges(pixel_index, geometric, spread, features, shape, scale):
    """The pixels to sample again, finer, from `_PixelStats` of every pixel seen: (edges (e,), whole (e,) bool).

    Within a pixel: ``geometric``, or the direct radiance spanning `EDGE_SHADING` × ``scale`` (the
    image's largest value). Across pixels: a step between a pixel and its row or column neighbours
    in any feature (`transport._edges.refine`), the direct radiance's by the same tolerance. The
    sky's part is noisy and is left out. ``edges``, flat indices sorted, are the union of the pixels
    refined for their geometry (within or across pixels) and for the light of the exact sources;
    ``whole`` marks the former. The others' geometry is smooth, and so are the sky's and the
    sampled sources' light, which the base samples integrate.
    """
    geometry, light = features[:, :GEOMETRY_FEATURES], features[:, GEOMETRY_FEATURES:]
    for_geometry = refine(pixel_index, geometric, geometry, geometry_tolerances(geometry), shape)
    light_tolerance = np.full(light.shape[1], EDGE_SHADING * scale)
    for_light = refine(pixel_index, spread >= EDGE_SHADING * scale, light, light_tolerance, shape)
    edges = np.union1d(for_geometry, for_light)
    return edges, np.isin(edges, for_geometry)


def _known_visibility(pixel_index, stats, edges, shape):
    """The exact sources each of the ``edges`` need not trace at finer samples: (visible, known), (e, ⌈K₁/8⌉) uint8.

    The light of source k over pixel p is max(0, n·ω_k) V_k: the cosine is evaluated at every
    finer sample, and V_k is traced there unless it is *known*: the same, 1 or 0, at every base
    sample of p that faces ω_k, and contradicted by no facing base sample of p's four row and
    column neighbours. Then no shadow boundary of k is seen within p or between p and its
    neighbours, and V_k keeps the base samples' value (``visible``) over p; the samples that face
    away carry no light of k whatever V_k is. A boundary narrower than the base samples' spacing
    (1/√spp of a pixel) can still pass unseen, as it would in a pixel the detector does not
    refine. Packed per source like ``stats.unblocked``; a neighbour beyond the image's border is
    the pixel itself, one not seen contradicts both values.
    """
    height, width = shape
    unblocked = np.zeros((height * width, stats.unblocked.shape[1]), dtype=np.uint8)
    receives = np.full_like(unblocked, 0xFF)  # not seen: blocked and lit, against every value
    unblocked[pixel_index], receives[pixel_index] = stats.unblocked, stats.receives
    visible = receives[edges]
    known = ~(unblocked[edges] ^ visible)  # all facing samples lit (1, 1) or all blocked (0, 0)
    row, col = np.divmod(edges, width)
    for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        q = np.clip(row + dr, 0, height - 1) * width + np.clip(col + dc, 0, width - 1)
        known &= (visible & unblocked[q]) | (~visible & ~receives[q])  # q lit where p is, dark where p is
    return visible, known


def _shade(scene, tracer, lighting, sources, spp, rays, shift, pixels, bar, stats=False, known=None, whole=None):
    """Render the flat ``pixels`` at ``spp`` samples each: (pixel_index (d,), values (d, C), `_PixelStats` or None).

    ``sources`` the lighting's `_Sources`; ``rays`` sky rays per pixel (spp divides it), and as many
    for the sampled sources; ``shift`` (H·W, 3) the rotations of every
    pixel, two coordinates for the sky and one for the sampled sources. pixel_index keeps those of
    ``pixels`` that some sample sees geometry in. ``known`` = (visible, traced), (len(pixels), K₁)
    bool: the exact sources whose visibility each pixel takes as given (`_known_visibility`).
    ``whole`` (len(pixels),) bool: the pixels rendered under the whole lighting; the others' values
    are the light of the exact sources alone (default: all whole).
    """
    channels = lighting.channels
    _, pixel_index, _, samples = primary_samples(scene, spp, shading=True, pixels=pixels, tracer=tracer)
    hit = np.flatnonzero(np.any(samples["normal"] != 0, axis=1))
    row = np.searchsorted(pixels, pixel_index)[hit // spp]  # each hit sample's place in ``pixels``
    origin, normal = samples["origin"][hit], samples["normal"][hit]
    albedo = samples["albedo"][hit] if channels == 3 else (np.pi * samples["weight"][hit])[:, None]
    brdf = albedo.astype(np.float64) / np.pi
    direct = np.zeros((len(samples["normal"]), channels))
    known = None if known is None else (*known, row)
    irradiance = _source_irradiance(tracer, origin, normal, sources, scene.name, bar, lit=stats, known=known)
    if stats:
        irradiance, received, unblocked = irradiance
    direct[hit] = brdf * irradiance
    radiance = direct.copy()
    if stats:
        stats = _pixel_stats(samples, direct, hit, received, unblocked, spp, scene.camera.center)
    if whole is not None:  # the hit samples of the whole pixels
        rest = np.flatnonzero(whole[row])
        origin, normal, brdf, hit = origin[rest], normal[rest], brdf[rest], hit[rest]
    if len(sources.sampled) and len(hit):
        pixel_shift = shift[pixel_index[hit // spp], 2]
        source_rays = max(1, rays // spp)
        radiance[hit] += brdf * _sampled_source_irradiance(
            tracer, origin, normal, sources, pixel_shift, hit % spp, source_rays, spp, bar
        )
    if lighting.sh.shape[1] and np.any(lighting.sh != 0) and len(hit):
        # E₀ once per face and side seen (a face seen from its back has the flipped normal)
        face = samples["face"][hit]
        faces = np.asarray(scene.face_normals)[face]
        key = 2 * face + (np.einsum("ij,ij->i", normal, faces) < 0)
        keys, which = np.unique(key, return_inverse=True)
        side = np.where(keys % 2, -1.0, 1.0)[:, None] * np.asarray(scene.face_normals)[keys // 2]
        unoccluded = _unoccluded_irradiance(side, lighting.sh)[which]
        radiance[hit] += brdf * _sky_irradiance(
            tracer,
            origin,
            normal,
            unoccluded,
            shift[pixel_index[hit // spp], :2],
            hit % spp,
            lighting.sh,
            rays // spp,
            spp,
            bar,
        )
    return pixel_index, radiance.reshape(len(pixel_index), spp, channels).mean(axis=1), (stats if stats else None)


def _bounce_operator(scene, tracer, spp, bounces, settings):
    """(pixel_index (d,), `BounceOperator`) of the scene's interreflections, its final gather at the
    scene's ``spp``-sample camera rays: `build_bounce` as for a fitting transport of that spp, so
    that it is the same operator (and T_K's). The last `_OPERATORS_KEPT` are kept in this process."""
    key = (scene.content_hash, spp, bounces, settings)
    with _OPERATORS_LOCK:
        if key in _OPERATORS:
            _OPERATORS.move_to_end(key)
            return _OPERATORS[key]
    _, pixel_index, _, samples = primary_samples(scene, spp, tracer=tracer)
    what = f"the interreflections of scene {scene.name!r} (bounces={bounces})"
    operator, _ = build_bounce(scene, tracer, samples, spp, pixel_index, bounces, settings, what)
    with _OPERATORS_LOCK:
        _OPERATORS[key] = (pixel_index, operator)
        while len(_OPERATORS) > _OPERATORS_KEPT:
            _OPERATORS.popitem(last=False)
    return pixel_index, operator


def _interreflections(scene, tracer, lighting, sources, spp, rays, bounces, settings, bar):
    """The light that reaches the surface seen after 1 to K − 1 diffuse reflections: (pixel_index (d,), (d, C)).

    The lighting's direct irradiance at the M cache points, E₀ (M, C) = its `_Sources` (exact ones
    traced, `_source_irradiance`; sampled ones by ``rays`` rays per point) + the sky
    integrated with visibility by ``rays`` lattice rays per point (`_sky_irradiance`), both rotated
    by further streams of ``settings.seed``, is bounced by the operator
    (`BounceOperator.indirect_channels`): radiance, in the units of the direct image.
    """
    pixel_index, operator = _bounce_operator(scene, tracer, spp, bounces, settings)
    m, channels = operator.n_points, lighting.channels
    if m == 0:  # no gather ray meets the scene
        return pixel_index, np.zeros((len(pixel_index), channels))
    origin, normal = operator.origins, operator.normals
    E0 = np.zeros((m, channels))
    E0 += _source_irradiance(tracer, origin, normal, sources, scene.name, bar)
    slot = np.zeros(m, dtype=np.int64)  # one sample per cache point: the whole lattice
    if len(sources.sampled):
        shift = np.random.default_rng((settings.seed, 2)).random(m)
        E0 += _sampled_source_irradiance(tracer, origin, normal, sources, shift, slot, rays, 1, bar)
    if lighting.sh.shape[1] and np.any(lighting.sh != 0):
        sides, which = np.unique(normal, axis=0, return_inverse=True)  # E₀ of the sky once per normal
        unoccluded = _unoccluded_irradiance(sides.astype(np.float64), lighting.sh)[which.reshape(-1)]
        shift = np.random.default_rng((settings.seed, 1)).random((m, 2))
        E0 += _sky_irradiance(tracer, origin, normal, unoccluded, shift, slot, lighting.sh, rays, 1, bar)
    return pixel_index, operator.indirect_channels(E0)


def _blocks(n, spp):
    """Slices of [0, n): consecutive runs of pixels of at most `_SAMPLES_PER_BLOCK` samples each."""
    per = max(1, _SAMPLES_PER_BLOCK // spp)
    for start in range(0, n, per):
        yield slice(start, start + per)


@one_blas_thread()
def render_lighting(scene, lighting, *, quality=DEFAULT_QUALITY, seed=0, bounces=1, progress=False):
    """The image of ``scene`` under ``lighting``: sources at their directions, the sky integrated with visibility.

    Parameters
    ----------
    scene : Scene
    lighting : Lighting
        One or three channels; SH radiance and directional sources (DESIGN.md §4).
    quality : {'draft', 'default', 'final'}, default='default'
        Sub-pixel samples and sky rays per pixel (`QUALITY`).
    seed : int, default=0
        Seed of the sky rays' per-pixel rotations and of the interreflections' rays
        (``BounceSettings.seed``); different seeds give independent noise.
    bounces : int, default=1
        K, surface interactions per light path (DESIGN.md §9; Mitsuba's ``max_depth`` is K + 1):
        1 is direct light only; K > 1 adds up to K − 1 diffuse interreflections (module docstring).
    progress : bool, default=False
        Show a progress bar over the rays.

    Returns
    -------
    image : (H, W) for one channel, (H, W, 3) for RGB, float32
        Linear radiance in the lighting's units; pixels that see no geometry are 0.

    Raises
    ------
    InputError
        When ``quality`` is not a preset, ``bounces`` not an integer in [1, 64], or the camera sees
        no geometry.
    """
    spp, edge_spp, rays = _preset(quality)
    check_bounces(bounces)
    cam = scene.camera
    shape = (cam.height, cam.width)
    tracer = EmbreeTracer(scene.triangles)
    pixels = cam.height * cam.width
    shift = np.column_stack(
        [np.random.default_rng(seed).random((pixels, 2)), np.random.default_rng((seed, 2)).random(pixels)]
    )
    sources = _split_sources(lighting, rays // spp)
    image = np.zeros((pixels, lighting.channels), dtype=np.float32)
    adaptive = edge_spp > spp

    from tqdm import tqdm

    with tqdm(desc=f"render {scene.name}", unit="ray", unit_scale=True, disable=not progress, leave=False) as bar:
        parts = [
            _shade(scene, tracer, lighting, sources, spp, rays, shift, np.arange(pixels)[block], bar, stats=adaptive)
            for block in _blocks(pixels, spp)
        ]
        pixel_index = np.concatenate([p[0] for p in parts])
        if len(pixel_index) == 0:
            raise InputError(f"scene {scene.name!r}: the camera sees no geometry (every camera ray misses)")
        values = np.concatenate([p[1] for p in parts])
        image[pixel_index] = values
        if adaptive:
            stats = _PixelStats(*(np.concatenate([p[2][k] for p in parts]) for k in range(len(_PixelStats._fields))))
            scale = max(float(values.max()), 1e-30)
            edges, whole = _edges(pixel_index, stats.geometric, stats.spread, stats.features, shape, scale)
            visible, known = _known_visibility(pixel_index, stats, edges, shape)
            # the other edges keep their base samples' sky and sampled sources: their value less their exact sources'
            smooth = np.zeros((pixels, lighting.channels))
            smooth[pixel_index] = values - stats.features[:, GEOMETRY_FEATURES:]
            smooth = np.where(whole[:, None], 0.0, smooth[edges])
            del parts, stats
            image[edges] = 0.0  # a pixel none of whose finer samples hits sees no geometry
            n_exact = len(sources.exact)
            for block in _blocks(len(edges), edge_spp):
                given = np.unpackbits(known[block], axis=1, count=n_exact).astype(bool)
                lit = np.unpackbits(visible[block], axis=1, count=n_exact).astype(bool)
                fine_index, fine, _ = _shade(
                    scene,
                    tracer,
                    lighting,
                    sources,
                    edge_spp,
                    rays,
                    shift,
                    edges[block],
                    bar,
                    known=(lit, ~given),
                    whole=whole[block],
                )
                image[fine_index] = fine
            image[edges] += smooth.astype(np.float32)
        if bounces > 1:  # smooth light: the base samples suffice, a cache point gets one sample's sky rays
            settings = BounceSettings(pixel_rays=QUALITY[quality]["bounce_rays"], seed=seed)
            bounce_index, indirect = _interreflections(
                scene, tracer, lighting, sources, spp, rays // spp, bounces, settings, bar
            )
            image[bounce_index] += indirect.astype(np.float32)
    image = image.reshape(cam.height, cam.width, lighting.channels)
    return image[..., 0] if lighting.channels == 1 else image
