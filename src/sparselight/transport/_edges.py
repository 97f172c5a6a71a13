"""Where a pixel's sub-pixel samples disagree: the adaptive anti-aliasing shared by the renderer and the transport.

Both sample each pixel at S stratum centres (`primary_samples`), the midpoint rule for its box
filter, which integrates a smooth (linear) integrand exactly and aliases where a discontinuity
crosses the pixel. Such a pixel is sampled again with more samples (`sparselight.render`:
``edge_spp``; `sparselight.transport.build_transport`: ``adaptive_spp``). A pixel is refined when

- **within** it, its samples disagree (`geometry_stats`): some hit geometry and some miss; their
  normals spread over `EDGE_NORMAL_DEG` from their mean (a crease or a silhouette); their albedo
  differs; their distances from the eye differ by `EDGE_DEPTH` of the nearest (a depth edge);
  and what each caller adds for its light: the spread of the sources' light (`sparselight.render`)
  or of the shadow patterns over the N directions (`shadow_edges`);
- **across** pixels, any of those features (coverage, mean normal, albedo, distance, and the
  renderer's mean source light; the transport's shadows are compared within pixels only) makes a
  step rather than a ramp between the pixel and its row or column neighbours (`bends`), by the
  same tolerances (`geometry_tolerances`): an edge that falls between the few samples of a pixel
  shows there, and a pixel none of whose samples hit may lie beside one (`refine`).

The tolerances are those of any visible difference: 10° of normal and 5 % of depth are far above
the float32 noise of flat surfaces and far below a real crease or an object in front of another;
albedo and coverage compare exactly (1e-6); light, 1/255 of the image's maximum, one grey level on
the scale of the paper's RMS (DESIGN.md §1). Each tolerance is scaled by a factor ``tolerance``
(default 1): 0 refines every pixel, ``inf`` none; a measure refines when it is ≥ its tolerance.
"""

import numpy as np

__all__ = [
    "EDGE_NORMAL_DEG",
    "EDGE_DEPTH",
    "EDGE_SHADING",
    "GEOMETRY_FEATURES",
    "bends",
    "detector_key",
    "geometry_stats",
    "geometry_tolerances",
    "refine",
    "shadow_edges",
]

EDGE_NORMAL_DEG = 10.0  # normals of one pixel spread over more than this: a crease or a silhouette
EDGE_DEPTH = 0.05  # distances from the eye differ by more than this fraction: a depth edge
EDGE_SHADING = 1.0 / 255  # light of the samples spans more than this × the image's maximum
_EXACT = 1e-6  # coverage and albedo (both in [0, 1]) differ at all
GEOMETRY_FEATURES = 8  # coverage, mean normal (3), mean RGB albedo (3), mean distance
_RULES = 1  # the version of the rules below, in the transport's cache key: bump it when they change


def detector_key(adaptive_spp, tolerance):
    """What an adaptive transport depends on beyond the scene, directions and spp (its cache key): a string."""
    constants = (EDGE_NORMAL_DEG, EDGE_DEPTH, EDGE_SHADING, _EXACT, _RULES)
    return f"adaptive_spp={adaptive_spp},tolerance={tolerance!r},detector={constants!r}"


def bends(image, tolerance):
    """(H, W) bool: where |2 v_p − v_left − v_right| or the same down the column is ≥ 2 × ``tolerance``.

    ``image`` (H, W, F), ``tolerance`` (F,) or a number. Zero on a linear ramp (which a pixel's box
    filter integrates exactly); large on both sides of a step between neighbouring pixels.
    """
    v = np.pad(image, ((1, 1), (1, 1), (0, 0)), mode="edge")
    across = np.abs(2 * v[1:-1, 1:-1] - v[1:-1, :-2] - v[1:-1, 2:])
    down = np.abs(2 * v[1:-1, 1:-1] - v[:-2, 1:-1] - v[2:, 1:-1])
    return np.any(np.maximum(across, down) >= 2 * np.asarray(tolerance), axis=2)


def geometry_stats(samples, spp, eye, tolerance=1.0):
    """Whether each pixel's samples disagree in geometry, and its features: (geometric (d,) bool, features (d, 8)).

    ``samples`` as `primary_samples` returns them with ``shading=True`` (``albedo`` is needed),
    ``spp`` per pixel; ``eye`` (3,) the camera centre. ``geometric``: some samples hit and some miss;
    the normals spread over `EDGE_NORMAL_DEG` from their mean; the albedo differs; the distance from
    the eye differs by `EDGE_DEPTH` of its smallest (each tolerance × ``tolerance``). ``features``:
    coverage, mean normal (3), mean RGB albedo (3), mean distance (over the samples that hit).
    """
    d = len(samples["normal"]) // spp
    hit = np.any(samples["normal"] != 0, axis=1).reshape(d, spp)
    n_hit = np.maximum(hit.sum(axis=1), 1)[:, None]
    normal = samples["normal"].reshape(d, spp, 3).astype(np.float64)
    mean = normal.sum(axis=1)
    mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-30)
    cos = np.where(hit, np.einsum("psk,pk->ps", normal, mean), 1.0)
    albedo = samples["albedo"].reshape(d, spp, 3)
    big = np.where(hit[..., None], albedo, -np.inf).max(axis=1)
    small = np.where(hit[..., None], albedo, np.inf).min(axis=1)
    depth = np.linalg.norm(samples["origin"].astype(np.float64) - eye, axis=1).reshape(d, spp)
    near = np.where(hit, depth, np.inf).min(axis=1)
    far = np.where(hit, depth, -np.inf).max(axis=1)
    spread_deg = np.degrees(np.arccos(np.clip(cos.min(axis=1), -1.0, 1.0)))
    geometric = (
        (np.ptp(hit.astype(np.float64), axis=1) >= tolerance * _EXACT)  # 1 where some hit and some miss
        | (spread_deg >= tolerance * EDGE_NORMAL_DEG)
        | np.any(big - small >= tolerance * _EXACT, axis=1)
        | (far - near >= tolerance * EDGE_DEPTH * near)
    )
    mean_depth = np.where(hit, depth, 0.0).sum(axis=1) / n_hit[:, 0]
    features = np.concatenate([hit.mean(axis=1)[:, None], mean, albedo.sum(axis=1) / n_hit, mean_depth[:, None]], 1)
    return geometric, features


def geometry_tolerances(features, tolerance=1.0):
    """(8,) tolerances of the geometry features of `geometry_stats` (d, 8) across pixels, × ``tolerance``.

    The distance's is `EDGE_DEPTH` of the median distance of the pixels.
    """
    depth_scale = max(float(np.median(features[:, 7])), 1e-30)
    base = np.concatenate(
        [[_EXACT], np.full(3, np.sin(np.radians(EDGE_NORMAL_DEG))), np.full(3, _EXACT), [EDGE_DEPTH * depth_scale]]
    )
    return tolerance * base


def shadow_edges(spread, spp, scale, tolerance=1.0):
    """(d,) bool: pixels whose samples' shadows disagree enough that a sun from a random direction shows it.

    ``spread`` (d,) is the standard deviation over a pixel's ``spp`` samples of their term
    ρ/π · max(0, n·ω_k) · V(x, ω_k) of paper Eq. 2, averaged over the N directions
    (`trace_sources` with ``spread=True``); ``scale`` the largest value of T.

    With S stratified samples, a pixel crossed by an edge is estimated with an error of about
    σ · S^(−3/4), σ the samples' standard deviation (the variance of stratified sampling of a
    discontinuity falls as S^(−3/2): Mitchell, "Consequences of stratified sampling in graphics",
    SIGGRAPH 1996). Averaged over the directions, that is the pixel's expected aliasing error under
    one directional light from a direction drawn at random, the lighting of a probe with a sun. A
    pixel is refined when it reaches `EDGE_SHADING` × ``scale`` (× ``tolerance``): one grey level of
    the brightest pixel under that light. A smooth change of n·ω over a pixel (a curved surface)
    is integrated exactly by the samples but spreads them too; it stays far below that.
    """
    return spread * float(spp) ** -0.75 >= tolerance * EDGE_SHADING * scale


def refine(pixel_index, within, features, feature_tolerance, shape):
    """Flat indices (sorted) of the pixels to sample again, finer.

    ``pixel_index`` (d,) the pixels seen, ``within`` (d,) bool their own verdicts, ``features``
    (d, F) and ``feature_tolerance`` (F,) what `bends` compares between neighbours over the
    (H, W) ``shape`` (pixels not seen have features 0); background pixels beside a step are included.
    """
    grid = np.zeros((shape[0] * shape[1], features.shape[1]))
    grid[pixel_index] = features
    across = bends(grid.reshape(shape[0], shape[1], -1), feature_tolerance).ravel()
    return np.union1d(pixel_index[within], np.flatnonzero(across))
