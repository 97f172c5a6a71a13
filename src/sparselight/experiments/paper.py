"""The paper's synthetic experiments, regenerated on our builtin scenes and probes.

`run_paper_experiments` rebuilds every synthetic table and figure of Mei, Ling & Jacobs, TIP 2011:

- **Tables 1 and 2** (Sec. 6.2): lighting recovery on the teacup and on the table with chairs under
  each probe, by SH, NNL (100 and 300 DS), SDP, Haar, the paper's method and ``sparse`` (when
  registered), with RMS (the paper's metric, 255 scale), relative L2 and fit times.
- **Table 3**: illumination transfer, teacup → table-chairs and back, under the kitchen stand-in;
  and the same **transfer under every probe**, with each method's mean and the mean ratios
  sparse / paper of transfer and recovery RMS (issue #8 asks for ≤ 0.8 and ≤ 1).
- **The modern peer** (issue #5, `sparselight.experiments.peer`): Mitsuba 3's differentiable
  renderer fitting a 64 × 32 environment map to the same image with Adam, at a wall-clock budget
  and run to convergence, rows "Mitsuba AD (budget)" and "Mitsuba AD (converged)" in Tables 1–3
  (truth from the renderer; its forward model is Mitsuba, not the transport, so the in-model rows
  are "—"). Its maps are rendered back with Mitsuba on both scenes.
- **Figures** 1 (flagpole, Sec. 3, plus PCA spectra), 2 (ℓ1 vs ℓ2 coefficients), 4 (harmonic
  images), 5–7 (truth vs every method; transfer), 12 (random projection vs PCA) and 13 (RMS vs
  number of directional sources kept, for a synthetic and a photo-like image).

Ground truth
------------
The truth is rendered by an independent renderer, Mitsuba 3 (`sparselight.reference`), path
tracing the same triangles under the same probe with **direct light only** (``bounces=1``): the
paper's image model, Eq. (1), has no interreflections. Each truth image is the mean of two
renders with different seeds; their difference measures the renderer's noise on every image
(reported). Without Mitsuba, a clearly labelled fallback truth is rendered from a transport with
4× the fitting directions. Every table is repeated **in-model**: the truth rendered from the
fitting transport itself (the probe integrated into its N cells), so that the error a method makes
inside its own model can be told apart from the floor set by discretisation and the renderer.

Images are gray like the paper's (mean of RGB). Methods run with one parameter set for every
scene and probe: ``sparselight.methods.COMPARISON``. Probes (shared/probes/README.md) stand in for
the paper's: interior → kitchen, royal_esplanade → building, pedestrian_overpass → campus; grace
is Debevec's own; quarry_01 is an extra column.

`run_paper_experiments` runs these as a sequence of stages (one function each, below it); the
figures and the report are written by `sparselight.experiments.paper_report`.
"""

import hashlib
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..envmap import bundled_probe, bundled_probe_names, envmap_to_weights, read_envmap
from ..errors import InputError
from ..io import file_sha256, linear_to_srgb, srgb_to_linear, write_json
from ..lighting import Lighting
from ..methods import method_class
from ..methods.paper import PaperBasis
from ..metrics import image_errors, rms255
from ..scene import builtin_scene
from ..solvers import l1ls_nonneg, nonneg_ridge
from ..transport import build_transport
from ._common import (
    ENV_FLOOR,
    ExperimentConfig,
    FitRunner,
    StepTimer,
    available_methods,
    cache_folder,
    cached_render,
    cpu_count,
    fit_seconds,
    floored,
    probe_folder,
    span_floor_image,
)
from . import peer
from .paper_report import TRANSFER_KEYS, write_figures, write_report

__all__ = ["run_paper_experiments", "PAPER_TABLE1", "PAPER_TABLE2", "PAPER_TABLE3", "PROBES"]

# -- the paper's numbers (typed in from Tables 1–3 and Sec. 6.3.4) --------------------------------
# Keys are the labels of `sparselight.methods.COMPARISON`; "paper" is the paper's "Proposed".
# The paper's column order is kitchen, grace, building, campus; here they are keyed by name.
PAPER_TABLE1 = {  # teacup: RMS per probe, average run time (s, MATLAB on a 1.73 GHz Core Duo)
    "SH": ({"kitchen": 8.00, "grace": 12.23, "building": 12.21, "campus": 7.39}, 0.01),
    "NNL (100 DS)": ({"kitchen": 55.74, "grace": 17.31, "building": 39.41, "campus": 74.87}, 9389.8),
    "NNL (300 DS)": ({"kitchen": 5.96, "grace": 2.80, "building": 1.87, "campus": 12.50}, 9389.8),
    "SDP": ({"kitchen": 3.21, "grace": 4.11, "building": 3.48, "campus": 1.26}, 10.9),
    "Haar": ({"kitchen": 3.42, "grace": 3.12, "building": 1.61, "campus": 0.96}, 1322.0),
    "paper": ({"kitchen": 2.33, "grace": 2.69, "building": 1.22, "campus": 1.09}, 11.8),
}
PAPER_TABLE2 = {  # table-chairs
    "SH": ({"kitchen": 11.09, "grace": 9.44, "building": 9.36, "campus": 8.64}, 0.01),
    "NNL (100 DS)": ({"kitchen": 15.26, "grace": 10.91, "building": 10.84, "campus": 12.20}, 9410.5),
    "NNL (300 DS)": ({"kitchen": 8.72, "grace": 10.90, "building": 10.73, "campus": 9.51}, 9410.5),
    "SDP": ({"kitchen": 7.29, "grace": 8.36, "building": 7.62, "campus": 6.49}, 11.2),
    "Haar": ({"kitchen": 5.92, "grace": 4.04, "building": 4.43, "campus": 5.20}, 1332.0),
    "paper": ({"kitchen": 5.71, "grace": 3.95, "building": 4.37, "campus": 4.90}, 12.0),
}
PAPER_TABLE3 = {  # transfer under kitchen: (teacup → table-chair, table-chair → teacup)
    "SH": (43.09, 52.25),
    "NNL (100 DS)": (57.21, 18.93),
    "NNL (300 DS)": (15.42, 13.07),
    "SDP": (18.89, 59.47),
    "Haar": (18.09, 15.93),
    "paper": (7.26, 5.60),
}
PEER_LABELS = ("Mitsuba AD (budget)", "Mitsuba AD (converged)")  # the modern peer's rows (issue #5)
PAPER_FIG12_TEACUP_RMS = 4.86  # Sec. 6.3.4: random projection instead of PCA, teacup


@dataclass(frozen=True)
class ProbeSpec:
    """A probe of shared/probes and the paper's probe it stands in for (None: an extra column)."""

    key: str
    paper: str | None
    files: tuple

    @property
    def column(self):
        return f"{self.paper}≈{self.key}" if self.paper and self.paper != self.key else self.key


PROBES = (
    ProbeSpec("interior", "kitchen", ("interior.exr", "interior.hdr")),
    ProbeSpec("grace", "grace", ("grace.exr", "grace.hdr")),
    ProbeSpec("royal_esplanade", "building", ("royal_esplanade.hdr", "royal_esplanade.exr")),
    ProbeSpec("pedestrian_overpass", "campus", ("pedestrian_overpass.hdr", "pedestrian_overpass.exr")),
    ProbeSpec("quarry_01", None, ("quarry_01.hdr", "quarry_01.exr")),
)
QUICK_PROBES = ("interior", "pedestrian_overpass")
TRANSFER_PROBE = "interior"  # Table 3: "rendered with ... kitchen"
FIG2_PROBE = "interior"  # Fig. 2: "the light probe in Figure 3 (a)" = kitchen
FIG13_PROBES = ("grace", "interior")  # Fig. 13 uses grace; the kitchen stand-in when grace is missing
SCENES = ("teacup", "table-chairs")  # Table 3's two directions between them: paper_report.TRANSFER_KEYS
_VARIANTS = (
    "renderer",
    "in_model",
)  # every table twice: against the renderer's truth, and in-model (the fitting transport's own image)

_BOUNCES = 1  # direct light only: the paper's model (Eq. 1) has no interreflections
_MITSUBA_SAMPLER = "ldsampler"
_MITSUBA_SUPERSAMPLE = 2
_TRUTH_VERSION = "sparselight.experiments.truth/1"
_L1_LAMBDA = 0.01  # the paper's λ (Sec. 6.1.2), as in PaperMethod
_PEER_EVAL_SEED = 2  # the peer's maps are rendered with a seed the truth (seeds 0, 1) does not use
_NOT_IN_MODEL = "not applicable: the peer's forward model is Mitsuba, not the transport"
_ISSUE8_TRANSFER_RATIO, _ISSUE8_RECOVERY_RATIO = 0.8, 1.0  # sparse / paper, mean RMS (issue #8)
_FIG1_COUNTS = (1, 2, 4, 8, 16, 32)
_FIG1_ELEVATION_DEG = 45.0


@dataclass(frozen=True)
class _Config(ExperimentConfig):
    mitsuba_seeds: tuple  # seeds of the Mitsuba truth renders averaged per image
    fallback_factor: int  # without Mitsuba: the truth transport has this many times the directions
    method_budget_s: float  # wall-clock budget per method over the whole run (s)
    ring: int  # Fig. 1: directional sources on the ring at 45° elevation
    peer_budget_s: float  # the peer's wall-clock budget per fit (s)
    peer_max_iter: int  # the peer's iteration cap when run to convergence
    peer_eval_spp: int  # spp of the Mitsuba renders of the peer's maps (ldsampler, one render)
    bounces: int = _BOUNCES  # K of every transport and every Mitsuba render (``--bounces``)

    @staticmethod
    def make(quick, bounces=_BOUNCES):
        if quick:
            return _Config(
                bounces=bounces,
                quick=True,
                size=64,
                n_directions=300,
                spp=4,
                mitsuba_spp=256,
                fig13_ks=(5, 10, 20, 30, 50, 100, 200, 300),
                mitsuba_seeds=(0, 1),
                fallback_factor=4,
                method_budget_s=45.0,
                ring=120,
                peer_budget_s=2.0,
                peer_max_iter=100,
                peer_eval_spp=256,
            )
        return _Config(
            bounces=bounces,
            quick=False,
            size=128,
            n_directions=977,
            spp=4,
            mitsuba_spp=4096,
            fig13_ks=(5, 10, 20, 30, 50, 75, 100, 150, 200, 300, 400, 500),
            mitsuba_seeds=(0, 1),
            fallback_factor=4,
            method_budget_s=400.0,
            ring=360,
            peer_budget_s=20.0,
            peer_max_iter=400,
            peer_eval_spp=1024,
        )


# -- probes -------------------------------------------------------------------------------------
def _extra_probes(folder):
    """ProbeSpecs (extra columns) for the .exr/.hdr files in ``folder`` that are none of `PROBES`' files, one a stem."""
    known = {f for spec in PROBES for f in spec.files} | {spec.key for spec in PROBES}
    extras = {}
    for path in sorted(folder.iterdir()):
        if path.suffix.lower() in (".exr", ".hdr") and path.name not in known and path.stem not in known:
            extras.setdefault(path.stem, ProbeSpec(path.stem, None, (path.name,)))
    return list(extras.values())


def _load_probes(probes, wanted, log, extras=False):
    """Probes to use: list of dicts (spec, env, path, source, sha256), and notes for the report.

    ``wanted`` keys of `PROBES`; with ``extras``, every other .exr/.hdr file of the folder follows
    as an extra column (a probe the paper does not have), so a run can cover probes of one's own.
    """
    folder, how = probe_folder(probes)
    bundled = set(bundled_probe_names())
    from .. import envmap as _envmap

    data_dir = Path(_envmap.__file__).parent / "data"  # where bundled_probe reads from
    out, notes = [], []
    others = _extra_probes(folder) if folder is not None else []
    if others and not extras:
        notes.append(
            f"{len(others)} other probe(s) in {folder} ({', '.join(s.key for s in others)}) are used by the full run "
            "only"
        )
    for spec in [spec for spec in PROBES if spec.key in wanted] + (others if extras else []):
        path = next((folder / f for f in spec.files if folder is not None and (folder / f).is_file()), None)
        if path is not None:
            env, source = read_envmap(path), f"{how} folder"
        elif spec.key in bundled:
            env, source = bundled_probe(spec.key), "bundled 256×128 CC0 copy"
            path = data_dir / f"{spec.key}.exr"
            if folder is not None:
                notes.append(f"{spec.key}: not found in {folder}; used the bundled 256×128 copy")
        else:
            where = f"in {folder}" if folder is not None else "among the bundled probes"
            notes.append(f"{spec.key} (the paper's {spec.paper}) is missing: not found {where}; its column is left out")
            log(f"[paper] probe {spec.key}: MISSING ({where})")
            continue
        env = floored(env)
        sha = (
            file_sha256(path)
            if path is not None and Path(path).is_file()
            else hashlib.sha256(env.tobytes()).hexdigest()
        )
        out.append({"spec": spec, "env": env, "path": str(path) if path else None, "source": source, "sha256": sha})
        log(f"[paper] probe {spec.key} ({spec.paper or 'extra'}): {source}, {env.shape[1]}x{env.shape[0]}")
    return out, notes, (str(folder) if folder is not None else None), how


# -- ground truth -------------------------------------------------------------------------------
def _mitsuba_status():
    """(variant, None) when Mitsuba renders here, else (None, reason)."""
    try:
        from ..reference import mitsuba_variant

        return mitsuba_variant(), None
    except Exception as exc:  # ImportError when not installed; anything else when no variant works
        return None, f"{type(exc).__name__}: {exc}"


def _truth_key(scene, probe_sha, spp, seed, bounces=_BOUNCES):
    h = hashlib.sha256(_TRUTH_VERSION.encode())
    for part in (
        scene.content_hash,
        probe_sha,
        str(spp),
        str(bounces),
        str(seed),
        _MITSUBA_SAMPLER,
        str(_MITSUBA_SUPERSAMPLE),
        repr(ENV_FLOOR),
    ):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:32]


def _mitsuba_render_cached(scene, env, probe_sha, spp, seed, folder, bounces=_BOUNCES):
    """Mitsuba render (H, W, 3) float32, from the on-disk cache when present; (image, cached)."""
    from ..reference import render_mitsuba

    path = folder / f"mitsuba-{_truth_key(scene, probe_sha, spp, seed, bounces)}.npy" if folder is not None else None
    shape = (scene.camera.height, scene.camera.width, 3)
    return cached_render(
        path,
        shape,
        lambda: render_mitsuba(
            scene,
            envmap=env,
            spp=spp,
            bounces=bounces,
            seed=seed,
            sampler=_MITSUBA_SAMPLER,
            envmap_supersample=_MITSUBA_SUPERSAMPLE,
        ),
        "Mitsuba truth",
    )


def _gray_weights(env, omega):
    """Gray (mean of RGB) directional-source irradiance of a probe on the directions: (N,)."""
    return envmap_to_weights(np.asarray(env, dtype=np.float64).mean(axis=2), omega)[:, 0]


def _cell(truth, rec, lighting, status):
    if lighting is None:
        return {"status": status}
    e = image_errors(truth, rec)
    fit_s, solve_s = fit_seconds(lighting)
    return {
        "status": status,
        "rms255": e["rms255"],
        "rel_l2": e["rel_l2"],
        "fit_s": fit_s,
        "solve_s": solve_s,
        "n_sources": int(lighting.n_sources),
    }


def _recovery(lighting, transport, truth, quality):
    """A lighting's image on the transport's geometry pixels, (d,): against the renderer's truth an image of
    the lighting (DESIGN.md §9, `Lighting.render` at ``quality`` with the transport's bounces, those of the
    truth), against the in-model truth the transport's own model."""
    if truth == "renderer":
        return transport.from_image(lighting.render(transport, quality=quality, bounces=transport.bounces))
    return lighting.render_on_grid(transport)


def _mean_rms(cells):
    """{"mean_rms255", "cases"} over the cells that hold an RMS."""
    v = [c["rms255"] for c in cells if c and "rms255" in c]
    return {"mean_rms255": float(np.mean(v)) if v else None, "cases": len(v)}


def _ratio(cells_a, cells_b, target):
    """Mean RMS of method a over method b, on the cases where both have one; with the target it must meet."""
    both = [(a["rms255"], b["rms255"]) for a, b in zip(cells_a, cells_b) if a and b and "rms255" in a and "rms255" in b]
    if not both:
        return {"ratio": None, "cases": 0, "target": target, "holds": None}
    ma, mb = (float(np.mean(v)) for v in zip(*both))
    return {
        "mean_a": ma,
        "mean_b": mb,
        "ratio": ma / mb,
        "cases": len(both),
        "target": target,
        "holds": bool(ma / mb <= target),
    }


# -- the modern peer ---------------------------------------------------------------------------------
def _run_peer(cfg, scenes, fit, truth, pkeys, variant, log):
    """The modern peer (`peer.fit_envmap`) on every scene and probe, its maps rendered by Mitsuba on both scenes.

    Returns
    -------
    info : dict
        Availability (with the reason when unavailable) and the one parameter set.
    cells : dict
        cells[(scene, probe)][label]: recovery cell (RMS against the renderer's truth, wall time,
        iterations, stopping reason, final loss) for each of `PEER_LABELS`.
    images : dict
        images[(fitted on, rendered on, probe, label)]: (d,) gray Mitsuba render of that map
        (``cfg.peer_eval_spp`` spp, ldsampler, seed `_PEER_EVAL_SEED`).
    """
    from ..reference import render_mitsuba

    reason = "Mitsuba is unavailable (the peer renders with it)" if variant is None else peer.peer_status()[1]
    info = {
        "labels": list(PEER_LABELS),
        "status": "unavailable" if reason else "available",
        "reason": reason,
        "params": {
            "envmap": f"{peer.ENVMAP_WIDTH}x{peer.ENVMAP_ROWS - 1} gray, Mitsuba layout "
            f"{peer.ENVMAP_ROWS}x{peer.ENVMAP_WIDTH}",
            "parametrisation": "L = L0 exp(u)",
            "spp_per_iteration": peer.SPP_PER_ITERATION,
            "learning_rate": peer.LEARNING_RATE,
            "window": peer.WINDOW,
            "rtol": peer.RTOL,
            "budget_s": cfg.peer_budget_s,
            "max_iter": cfg.peer_max_iter,
            "eval_spp": cfg.peer_eval_spp,
            "eval_sampler": _MITSUBA_SAMPLER,
        },
    }
    cells, images = {}, {}
    if reason:
        log(f"[paper] Mitsuba AD peer: unavailable ({reason})")
        return info, cells, images
    for key in pkeys:
        for name in SCENES:
            tag = f"Mitsuba AD {name} / {key}"
            b = truth["renderer"][name][key]
            try:
                res = peer.fit_envmap(
                    scenes[name],
                    fit[name].pixel_index,
                    b,
                    budget_s=cfg.peer_budget_s,
                    max_iter=cfg.peer_max_iter,
                    bounces=cfg.bounces,
                    log=lambda line, tag=tag: log(f"[paper]   {tag}: {line}"),
                )
                states = dict(zip(PEER_LABELS, (res.budget, res.converged)))
                for label, state in states.items():
                    for dst in SCENES:
                        img = render_mitsuba(
                            scenes[dst],
                            envmap_bitmap=state.rgb,
                            spp=cfg.peer_eval_spp,
                            bounces=cfg.bounces,
                            seed=_PEER_EVAL_SEED,
                            sampler=_MITSUBA_SAMPLER,
                        )
                        images[(name, dst, key, label)] = fit[dst].from_image(img.mean(axis=2))
            except Exception as exc:  # the peer's failure is a result, not a crash
                cells[(name, key)] = {
                    label: {"status": f"failed: {type(exc).__name__}: {exc}"} for label in PEER_LABELS
                }
                log(f"[paper] {tag}: FAILED ({type(exc).__name__}: {exc})")
                continue
            cells[(name, key)] = {
                label: {
                    "status": "ok",
                    **image_errors(b, images[(name, name, key, label)]),
                    "fit_s": st.wall_s,
                    "iterations": st.iterations,
                    "stop": st.stop,
                    "loss": st.loss,
                    "initial_level": res.initial_level,
                }
                for label, st in states.items()
            }
            log(
                f"[paper] {tag}: "
                + "; ".join(
                    f"{label.split('(')[1][:-1]} {c['iterations']} it, {c['fit_s']:.1f} s ({c['stop']}), RMS "
                    f"{c['rms255']:.2f}"
                    for label, c in cells[(name, key)].items()
                )
            )
    return info, cells, images


# -- the run ------------------------------------------------------------------------------------------
def run_paper_experiments(out, *, quick=False, probes=None, cache=True, progress=True, log=print, bounces=_BOUNCES):
    """Regenerate the paper's synthetic tables and figures; write a report into ``out``.

    Parameters
    ----------
    out : path-like
        Output folder (created): ``report.md``, ``report.html``, ``results.json`` (every number)
        and PNG figures.
    quick : bool, default=False
        A smoke test: 64² images, N = 300, two bundled probes (interior, pedestrian_overpass),
        Mitsuba at 2 × 256 spp, the peer with a 2 s budget, at most 100 iterations, its maps
        rendered at 256 spp; otherwise 128², N = 977, every probe, Mitsuba at 2 × 4096 spp, the
        peer with a 20 s budget, at most 400 iterations, its maps rendered at 1024 spp (one render
        each: at the truth's 2 × 4096 spp its 40 renders alone would take ~15 min here).
    probes : path-like, optional
        Folder of full-size probes. Default: ``../shared/probes`` beside the repository when it
        exists, else the bundled 256×128 copies (which lack grace; the report says so).
    cache : bool or path-like, default=True
        Transport cache and Mitsuba truth cache (same folder; see `build_transport`).
    progress : bool, default=True
        Progress bars while ray tracing.
    log : callable, default=print
        Receives one line per step.
    bounces : int, default=1
        K surface interactions (DESIGN.md §9) of the fitting transports and of the Mitsuba truth
        alike (and of the peer's forward model): 1 is the paper's direct-light model; K > 1 the
        same experiment with interreflections in both (`build_transport`'s ``bounces``).

    Returns
    -------
    dict
        The contents of ``results.json``.
    """
    t_start = time.perf_counter()
    cfg = _Config.make(bool(quick), bounces)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    step = StepTimer()

    log(
        f"[paper] {'quick' if cfg.quick else 'full'} run: {cfg.size}x{cfg.size}, N={cfg.n_directions}, spp {cfg.spp} "
        f"-> {out}"
    )

    probe_list, probe_notes, probe_folder, probe_how = _select_probes(cfg, probes, log)
    pkeys = [p["spec"].key for p in probe_list]
    step("probes")

    # the compared methods (sparselight.methods.COMPARISON), one time budget each
    from ..demo import comparison

    methods, method_info = available_methods(log, "paper")
    labels = [label for label, _, _ in comparison()]
    runner = FitRunner(log, "paper", cfg.method_budget_s)

    scenes, fit = _transports(cfg, cache, progress, log)
    step("transports")

    truth, truth_info = _ground_truth(cfg, scenes, fit, probe_list, cache, progress, log)
    variant, renderer_label = truth_info["mitsuba_variant"], truth_info["renderer"]
    step("ground truth")

    # Tables 1 and 2, against the renderer's truth and in-model; recs: the renderer variant's recoveries (Figs. 5, 6)
    tables, lightings, images = {}, {}, {}
    for v in _VARIANTS:
        tables[v], lightings[v], images[v] = _recovery_tables(
            v, truth[v], fit, pkeys, labels, methods, method_info, runner, log, cfg.render_quality
        )
        step(f"tables 1-2 ({v})")
    recs = images["renderer"]

    peer_info, peer_images = _peer_rows(cfg, scenes, fit, truth, pkeys, variant, tables, recs, log)
    step("Mitsuba AD peer")

    all_labels = labels + list(PEER_LABELS)
    transfer_all, transfer, transfer_imgs, tkey = _transfer_tables(
        truth, fit, pkeys, all_labels, tables, lightings, peer_images, log, cfg.render_quality
    )
    transfer_means, sparse_vs_paper = _sparse_vs_paper(transfer_all, tables, pkeys, all_labels, log)
    step("transfer")

    fig12, fig12_imgs, f12key = _fig12_data(truth, fit, pkeys, tables, recs, runner, log, cfg.render_quality)
    step("fig 12")

    basis = PaperBasis(fit["teacup"])  # the teacup's reduced problem (Eq. 7), shared by Figs. 13 and 2
    fig13 = _fig13_data(cfg, basis, truth, pkeys, lightings, runner, log)
    step("fig 13")

    fig2 = _fig2_data(basis, truth, pkeys, lightings, log)
    step("fig 2")

    fig1, fig1_images, spectra = _fig1_data(cfg, fit, cache, progress)
    step("fig 1")

    figs = write_figures(
        out,
        cfg,
        fit=fit,
        truth=truth,
        floors=truth_info["floor"],
        recs=recs,
        pkeys=pkeys,
        variant=variant,
        transfer_imgs=transfer_imgs,
        tkey=tkey,
        fig1=fig1,
        fig1_images=fig1_images,
        spectra=spectra,
        fig2=fig2,
        fig12_imgs=fig12_imgs,
        f12key=f12key,
        fig13=fig13,
    )
    step("figures")

    # --- report ---
    results = {
        "experiment": "paper",
        "quick": cfg.quick,
        "config": {
            "size": cfg.size,
            "n_directions": cfg.n_directions,
            "spp": cfg.spp,
            "mitsuba_spp": cfg.mitsuba_spp,
            "mitsuba_seeds": list(cfg.mitsuba_seeds),
            "bounces": cfg.bounces,
            "fallback_factor": cfg.fallback_factor,
            "method_budget_s": cfg.method_budget_s,
            "gray": True,
        },
        "probes": [
            {
                "key": p["spec"].key,
                "paper": p["spec"].paper,
                "source": p["source"],
                "path": p["path"],
                "sha256": p["sha256"],
                "shape": list(p["env"].shape),
            }
            for p in probe_list
        ],
        "probe_folder": probe_folder,
        "probe_folder_choice": probe_how,
        "probe_notes": probe_notes,
        "truth": truth_info,
        "methods": method_info,
        "tables": {
            "table1": {v: tables[v]["teacup"] for v in _VARIANTS},
            "table2": {v: tables[v]["table-chairs"] for v in _VARIANTS},
            "table3": transfer,
            "transfer_all_probes": {"renderer": transfer_all, "mean": transfer_means},
        },
        "sparse_vs_paper": sparse_vs_paper,
        "peer": peer_info,
        "paper": {
            "table1": PAPER_TABLE1,
            "table2": PAPER_TABLE2,
            "table3": PAPER_TABLE3,
            "fig12_teacup_rms": PAPER_FIG12_TEACUP_RMS,
        },
        "fig1": fig1,
        "fig2": {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in fig2.items()},
        "fig12": fig12,
        "fig13": fig13,
        "skipped": runner.skipped,
        "failures": runner.failures,
        "method_time_s": runner.used,
        "figures": [p.name for p in figs],
        "timings_s": step.steps,
        "machine": {"python": platform.python_version(), "machine": platform.machine(), "cpus": cpu_count()},
    }
    results["wall_s"] = time.perf_counter() - t_start
    write_report(
        out, results, probe_list, all_labels, variant, renderer_label, cfg, scenes=SCENES, transfer_probe=TRANSFER_PROBE
    )
    write_json(out / "results.json", results)
    log(f"[paper] report: {out / 'report.html'} ({results['wall_s']:.0f} s)")
    return results


# -- the run's stages, in the order run_paper_experiments calls them ---------------------------------
def _select_probes(cfg, probes, log):
    """The probes of this run (the quick run: two): (probe_list, notes, folder, how), as `_load_probes`.

    Raises `InputError` when none is available.
    """
    wanted = QUICK_PROBES if cfg.quick else tuple(p.key for p in PROBES)
    probe_list, probe_notes, probe_folder, probe_how = _load_probes(probes, wanted, log, extras=not cfg.quick)
    if not probe_list:
        raise InputError("no probes available")
    if cfg.quick:
        probe_notes.append("quick run: only the probes interior and pedestrian_overpass")
    return probe_list, probe_notes, probe_folder, probe_how


def _transports(cfg, cache, progress, log):
    """The builtin scenes and their fitting transports (N = ``cfg.n_directions``): ({name: Scene}, {name: Transport}).

    Each transport's Gram matrix is computed here, once, and shared by every method.
    """
    scenes = {name: builtin_scene(name, cfg.size, cfg.size) for name in SCENES}
    fit = {}
    for name, scene in scenes.items():
        log(f"[paper] transport {name}: N={cfg.n_directions}, spp {cfg.spp}")
        fit[name] = build_transport(
            scene, cfg.n_directions, cfg.spp, cache=cache, progress=progress, bounces=cfg.bounces
        )
        _ = fit[name].gram  # computed once, shared by every method
    return scenes, fit


def _ground_truth(cfg, scenes, fit, probe_list, cache, progress, log):
    """The truth images of every scene under every probe, and what is known about them.

    Returns
    -------
    truth : dict
        truth["renderer"][scene][probe key]: (d,) gray truth over the transport's geometry pixels,
        the mean of Mitsuba renders with seeds ``cfg.mitsuba_seeds`` (cached on disk), or without
        Mitsuba the fallback: a transport with ``cfg.fallback_factor``× the directions.
        truth["in_model"][scene][probe key]: (d,) the fitting transport's own image under the probe.
    info : dict
        ``results["truth"]``: the renderer's description, Mitsuba's variant (or why it is
        unavailable), the renderer's noise RMS per image (None for the fallback), the gap and the
        floor (`span_floor_image`) per image, and whether every Mitsuba render came from the cache.
    """
    variant, why_not = _mitsuba_status()
    folder = cache_folder(cache)
    penv = {p["spec"].key: p["env"] for p in probe_list}
    psha = {p["spec"].key: p["sha256"] for p in probe_list}
    truth = {"renderer": {}, "in_model": {}}
    noise, floors, truth_cached = {}, {}, []
    if variant is not None:
        light = "direct light only: bounces=1" if cfg.bounces == 1 else f"bounces={cfg.bounces}"
        renderer_label = (
            f"Mitsuba 3 ({variant}, path tracer, {light}, {_MITSUBA_SAMPLER}, "
            f"mean of {len(cfg.mitsuba_seeds)} renders × {cfg.mitsuba_spp} spp)"
        )
        log(f"[paper] ground truth: {renderer_label}")
    else:
        renderer_label = (
            f"FALLBACK (Mitsuba unavailable: {why_not}): our transport with {cfg.fallback_factor}× the fitting "
            f"directions (N={cfg.fallback_factor * cfg.n_directions}, spp {cfg.spp}) — not an independent renderer"
        )
        log(f"[paper] ground truth: {renderer_label}")
    fine = {}
    for name, scene in scenes.items():
        tr = fit[name]
        if variant is None:
            fine[name] = build_transport(
                scene,
                cfg.fallback_factor * cfg.n_directions,
                cfg.spp,
                cache=cache,
                progress=progress,
                bounces=cfg.bounces,
            )
            assert np.array_equal(fine[name].pixel_index, tr.pixel_index)
        for key, env in penv.items():
            truth["in_model"].setdefault(name, {})[key] = tr.render_weights(_gray_weights(env, tr.omega))
            if variant is not None:
                renders = []
                t0 = time.perf_counter()
                for seed in cfg.mitsuba_seeds:
                    img, was_cached = _mitsuba_render_cached(
                        scene, env, psha[key], cfg.mitsuba_spp, seed, folder, cfg.bounces
                    )
                    truth_cached.append(was_cached)
                    renders.append(img)
                gray = [tr.from_image(r.mean(axis=2)) for r in renders]
                img = np.mean(gray, axis=0)
                # noise of the mean of two independent renders: rms(a − b) / 2 (each has σ = rms(a − b)/√2)
                n = rms255(img, img + (gray[0] - gray[1]) / 2) if len(gray) == 2 else None
                noise.setdefault(name, {})[key] = n
                log(
                    f"[paper] truth {name} / {key}: Mitsuba {'(cached)' if all(truth_cached[-len(renders) :]) else ''} "
                    f"{time.perf_counter() - t0:.1f} s, noise RMS {n:.2f}"
                )
            else:
                img = fine[name].render_weights(_gray_weights(env, fine[name].omega))
                noise.setdefault(name, {})[key] = None
            truth["renderer"].setdefault(name, {})[key] = img
            gap = image_errors(img, truth["in_model"][name][key])
            ls = image_errors(img, span_floor_image(tr, img))
            floors.setdefault(name, {})[key] = {**gap, "ls_rms255": ls["rms255"], "ls_rel_l2": ls["rel_l2"]}
    info = {
        "renderer": renderer_label,
        "mitsuba_variant": variant,
        "mitsuba_unavailable_reason": why_not,
        "noise_rms255": noise,
        "floor": floors,
        "all_cached": bool(truth_cached) and all(truth_cached),
    }
    return truth, info


def _recovery_tables(v, truth, fit, pkeys, labels, methods, method_info, runner, log, quality):
    """Tables 1 (teacup) and 2 (table-chairs) against one truth: every method fitted to every scene and probe.

    Parameters
    ----------
    v : {"renderer", "in_model"}
        Which truth ``truth`` is (truth[scene][probe key]: (d,) image); named in the log.

    Returns
    -------
    cells : dict
        cells[scene][probe key][label]: `_cell` (RMS, rel. L2, times, or the status of a method
        unavailable, skipped or failed).
    lightings : dict
        lightings[scene][probe key][label]: the fitted `Lighting`, for the methods that fitted.
    images : dict
        images[scene][probe key]: [(label, (H, W) recovery, RMS)] for Figs. 5 and 6; filled for
        the renderer's truth only (for the in-model one, images[scene] is empty).
    """
    cells_v = {name: {} for name in SCENES}
    lightings_v = {name: {} for name in SCENES}
    images = {name: {} for name in SCENES}
    for name in SCENES:
        tr = fit[name]
        for key in pkeys:
            b = truth[name][key]
            cells = cells_v[name].setdefault(key, {})
            for label in labels:
                if method_info[label]["status"] == "unavailable":
                    cells[label] = {"status": "unavailable"}
            for label, mname, params in methods:
                lighting, status = runner.fit(label, method_class(mname)(**params), tr, b)
                rec = _recovery(lighting, tr, v, quality) if lighting is not None else None
                cells[label] = _cell(b, rec, lighting, status)
                if lighting is not None:
                    lightings_v[name].setdefault(key, {})[label] = lighting
                    if v == "renderer":
                        images[name].setdefault(key, []).append((label, tr.to_image(rec), cells[label]["rms255"]))
            msg = ", ".join(f"{lab} {c['rms255']:.2f}" for lab, c in cells.items() if "rms255" in c)
            log(f"[paper] {'table 1' if name == 'teacup' else 'table 2'} ({v}) {name} / {key}: {msg}")
    return cells_v, lightings_v, images


def _peer_rows(cfg, scenes, fit, truth, pkeys, variant, tables, recs, log):
    """The modern peer (issue #5): Mitsuba AD fitting an envmap to the renderer's truth, as rows of Tables 1 and 2.

    Runs `_run_peer` and adds its rows (`PEER_LABELS`) to ``tables`` (in-model: not applicable)
    and its recoveries to ``recs``, in place. Returns (info, images) of `_run_peer`.
    """
    peer_info, peer_cells, peer_images = _run_peer(cfg, scenes, fit, truth, pkeys, variant, log)
    for name in SCENES:
        for key in pkeys:
            for label in PEER_LABELS:
                cell = peer_cells.get((name, key), {}).get(label, {"status": "unavailable"})
                tables["renderer"][name][key][label] = cell
                tables["in_model"][name][key][label] = {"status": _NOT_IN_MODEL}
                if "rms255" in cell:
                    recs[name].setdefault(key, []).append(
                        (label, fit[name].to_image(peer_images[(name, name, key, label)]), cell["rms255"])
                    )
    return peer_info, peer_images


def _transfer_tables(truth, fit, pkeys, all_labels, tables, lightings, peer_images, log, quality):
    """Transfer under every probe (renderer truth); Table 3 is its kitchen stand-in column, plus its in-model variant.

    The lighting each method recovered from one scene is rendered on the other and compared with
    that scene's truth under the same probe (the peer's maps: their Mitsuba renders).

    Returns
    -------
    transfer_all : dict
        transfer_all[probe key]["src->dst"][label]: {"status", "rms255", "rel_l2"} (or the status of the recovery).
    transfer : dict
        Table 3: {"renderer": transfer_all[tkey], "in_model": {"src->dst": {label: cell}}}.
    transfer_imgs : dict
        transfer_imgs["src->dst"]: [(label, (H, W) image on dst, RMS)] under ``tkey`` (Fig. 7).
    tkey : str
        Table 3's probe: `TRANSFER_PROBE` when present, else the first.
    """
    pairs = [k.split("->") for k in TRANSFER_KEYS]
    tkey = TRANSFER_PROBE if TRANSFER_PROBE in pkeys else pkeys[0]
    transfer_all, transfer_imgs = {}, {}
    for key in pkeys:
        for src, dst in pairs:
            k = f"{src}->{dst}"
            cells = transfer_all.setdefault(key, {}).setdefault(k, {})
            b = truth["renderer"][dst][key]
            for label in all_labels:
                if label in PEER_LABELS:
                    tra = peer_images.get((src, dst, key, label))
                else:
                    lighting = lightings["renderer"][src].get(key, {}).get(label)
                    tra = _recovery(lighting, fit[dst], "renderer", quality) if lighting is not None else None
                if tra is None:
                    cells[label] = {"status": tables["renderer"][src][key][label]["status"]}
                    continue
                cells[label] = {"status": "ok", **image_errors(b, tra)}
                if key == tkey:
                    transfer_imgs.setdefault(k, []).append((label, fit[dst].to_image(tra), cells[label]["rms255"]))
            log(
                f"[paper] transfer ({key}) {k}: "
                + ", ".join(f"{lab} {c['rms255']:.2f}" for lab, c in cells.items() if "rms255" in c)
            )
    transfer = {"renderer": transfer_all[tkey], "in_model": {}}
    for src, dst in pairs:
        k = f"{src}->{dst}"
        cells = transfer["in_model"].setdefault(k, {})
        b = truth["in_model"][dst][tkey]
        for label in all_labels:
            lighting = lightings["in_model"][src].get(tkey, {}).get(label)
            if lighting is None:
                cells[label] = {"status": tables["in_model"][src][tkey][label]["status"]}
                continue
            cells[label] = {"status": "ok", **image_errors(b, lighting.render_on_grid(fit[dst]))}
        log(
            f"[paper] table 3 (in_model) {k}: "
            + ", ".join(f"{lab} {c['rms255']:.2f}" for lab, c in cells.items() if "rms255" in c)
        )
    return transfer_all, transfer, transfer_imgs, tkey


def _sparse_vs_paper(transfer_all, tables, pkeys, all_labels, log):
    """Each method's mean transfer RMS over every probe and direction, and the ratios sparse / paper (issue #8).

    Returns ({label: `_mean_rms`}, {"transfer": `_ratio`, "recovery": `_ratio`}); recovery is over
    both scenes and every probe, against the renderer's truth.
    """
    transfer_cells = {
        label: [transfer_all[key][k].get(label) for key in pkeys for k in TRANSFER_KEYS] for label in all_labels
    }
    recovery_cells = {
        label: [tables["renderer"][name][key].get(label) for name in SCENES for key in pkeys] for label in all_labels
    }
    transfer_means = {label: _mean_rms(c) for label, c in transfer_cells.items()}
    sparse_vs_paper = {
        "transfer": _ratio(transfer_cells.get("sparse", []), transfer_cells["paper"], _ISSUE8_TRANSFER_RATIO),
        "recovery": _ratio(recovery_cells.get("sparse", []), recovery_cells["paper"], _ISSUE8_RECOVERY_RATIO),
    }
    for what, r in sparse_vs_paper.items():
        if r["ratio"] is not None:
            log(
                f"[paper] sparse / paper, mean {what} RMS: {r['mean_a']:.2f} / {r['mean_b']:.2f} = {r['ratio']:.3f} "
                f"over {r['cases']} cases "
                f"(target <= {r['target']}: {'holds' if r['holds'] else 'FAILS'})"
            )
    return transfer_means, sparse_vs_paper


def _fig12_data(truth, fit, pkeys, tables, recs, runner, log, quality):
    """Fig. 12: the paper's method with a random projection instead of PCA, teacup, every probe, both truths.

    Returns
    -------
    fig12 : dict
        fig12[v][probe key]: {"random": `_cell`, "pca": the Table-1 cell of the paper's method}.
    fig12_imgs : tuple or None
        ((H, W) truth, [(label, (H, W) recovery, RMS)]): PCA and random projection under ``f12key``
        against the renderer's truth; None when the random-projection fit did not run.
    f12key : str
        The probe of the figure: `FIG2_PROBE` when present, else the first.
    """
    fig12 = {v: {} for v in _VARIANTS}
    fig12_imgs = None
    f12key = FIG2_PROBE if FIG2_PROBE in pkeys else pkeys[0]
    for v in _VARIANTS:
        for key in pkeys:
            b = truth[v]["teacup"][key]
            lighting, status = runner.fit(
                "paper (random projection)", method_class("paper")(projection="random"), fit["teacup"], b
            )
            rec = _recovery(lighting, fit["teacup"], v, quality) if lighting is not None else None
            pca = tables[v]["teacup"][key].get("paper", {})
            fig12[v][key] = {"random": _cell(b, rec, lighting, status), "pca": pca}
            if v == "renderer" and key == f12key and lighting is not None:
                pca_rec = next((img for lab, img, _ in recs["teacup"].get(key, []) if lab == "paper"), None)
                fig12_imgs = (
                    fit["teacup"].to_image(b),
                    [("PCA (Alg. 1)", pca_rec, pca.get("rms255", float("nan")))] if pca_rec is not None else [],
                )
                fig12_imgs[1].append(
                    ("random projection", fit["teacup"].to_image(rec), fig12[v][key]["random"]["rms255"])
                )
        log(
            f"[paper] fig 12 ({v}): "
            + ", ".join(
                f"{k} {c['random'].get('rms255', float('nan')):.2f} (PCA {c['pca'].get('rms255', float('nan')):.2f})"
                for k, c in fig12[v].items()
            )
        )
    return fig12, fig12_imgs, f12key


def _fig13_data(cfg, basis, truth, pkeys, lightings, runner, log):
    """Fig. 13: RMS vs number of directional sources kept (teacup, grace or the kitchen stand-in).

    One ℓ1 solve with all N sources on each of the in-model image, the renderer's truth and a
    photo-like version of it (`_photo_like`), then the k largest x_k kept for each k of
    ``cfg.fig13_ks`` (`PaperBasis.truncate` on ``basis``, the teacup's).

    Returns
    -------
    dict
        ``results["fig13"]``: "probe", "ks", per image kind its status, RMS per k and nonzero
        count (the photo-like one also against the clean truth), the check that k = 100
        reproduces Table 1's fit, and "photo" (how the photo-like image was made).
    """
    f13key = next((k for k in FIG13_PROBES if k in pkeys), pkeys[0])
    tr = basis.transport
    ks = [k for k in cfg.fig13_ks if k <= tr.n_directions]
    fig13 = {"probe": f13key, "ks": ks}
    photo_info = {}
    rng = np.random.default_rng(20110801)
    photo = _photo_like(truth["renderer"]["teacup"][f13key], rng, photo_info)
    fig13_inputs = {
        "in_model": truth["in_model"]["teacup"][f13key],
        "renderer": truth["renderer"]["teacup"][f13key],
        "photo_like": photo,
    }
    all_fits = {}
    for v, b in fig13_inputs.items():
        lighting_all, status = runner.fit(
            "paper (all sources)", method_class("paper")(max_sources=tr.n_directions), tr, b
        )
        all_fits[v] = lighting_all
        if lighting_all is None:
            fig13[v] = {"status": status}
            continue
        rms_fit, rms_clean = [], []
        for k in ks:
            rec = basis.truncate(b, lighting_all, k).render_on_grid(tr)
            rms_fit.append(rms255(b, rec))
            if v == "photo_like":
                rms_clean.append(rms255(fig13_inputs["renderer"], rec))
        fig13[v] = {"status": "ok", "rms255": rms_fit, "n_nonzero": int(lighting_all.n_sources)}
        if v == "photo_like":
            fig13[v]["rms255_vs_clean_truth"] = rms_clean
        log(f"[paper] fig 13 ({v}): " + ", ".join(f"{k}:{r:.2f}" for k, r in zip(ks, rms_fit)))
    # consistency: truncating to 100 must reproduce the Table-1 fit of the paper method (same solver, same image)
    for v in ("in_model", "renderer"):
        ref = lightings[v]["teacup"].get(f13key, {}).get("paper")
        if ref is not None and all_fits.get(v) is not None:
            rec100 = basis.truncate(fig13_inputs[v], all_fits[v], 100).render_on_grid(tr)
            fig13[v]["check_k100_vs_table_rms255"] = rms255(ref.render_on_grid(tr), rec100)
    fig13["photo"] = photo_info
    return fig13


def _fig2_data(basis, truth, pkeys, lightings, log):
    """Fig. 2: ℓ1 vs ℓ2 on the PCA-reduced problem (teacup, kitchen stand-in, in-model image).

    `_l1_vs_l2` on ``basis`` (the teacup's), plus "probe" and, when Table 1 has the paper
    method's in-model fit, "check_vs_paper_method_rms255": the ℓ1 solution truncated to 100
    sources against that fit. Returns that dict (coefficients as (N,) arrays).
    """
    tr = basis.transport
    f2key = FIG2_PROBE if FIG2_PROBE in pkeys else pkeys[0]
    b2 = truth["in_model"]["teacup"][f2key]
    fig2 = _l1_vs_l2(basis, b2, log)
    ref = lightings["in_model"]["teacup"].get(f2key, {}).get("paper")
    if ref is not None:
        s1 = fig2["x_l1"] / basis.norms / fig2["scale"]
        own = basis.truncate(b2, Lighting(np.zeros((1, 0)), tr.omega[s1 > 0], s1[s1 > 0][:, None]), 100)
        fig2["check_vs_paper_method_rms255"] = rms255(ref.render_on_grid(tr), own.render_on_grid(tr))
    fig2["probe"] = f2key
    return fig2


def _fig1_data(cfg, fit, cache, progress):
    """Fig. 1 (Sec. 3): the flagpole under n equal directional sources, and PCA spectra of source images.

    Returns
    -------
    fig1 : dict
        ``results["fig1"]``: counts n, elevation, deepest shadow and relative RMS contrast per n,
        and per spectrum its first 50 normalised eigenvalues and the components for 90% / 99%.
    images : list of (label, (H, W) image)
        The flagpole under each n.
    spectra : list of (label, (n,) PCA variances, descending, line style)
        Flagpole and teacup, a ring of ``cfg.ring`` sources at 45° and the N grid directions.
    """
    flag = builtin_scene("flagpole", cfg.size, cfg.size)
    flag_tr = build_transport(flag, cfg.n_directions, cfg.spp, cache=cache, progress=progress)
    el = np.radians(_FIG1_ELEVATION_DEG)
    fig1_images, fig1 = [], {"counts": list(_FIG1_COUNTS), "elevation_deg": _FIG1_ELEVATION_DEG}
    shadow_depth, contrast = [], []
    foot = flag.camera.project(np.zeros((1, 3)))[0][0]  # (column, row) of the pole's foot
    yy, xx = np.divmod(flag_tr.pixel_index, cfg.size)
    away = np.hypot(xx + 0.5 - foot[0], yy + 0.5 - foot[1]) > 0.04 * cfg.size  # off the pole's own pixels
    for n in _FIG1_COUNTS:
        phi = 2 * np.pi * (np.arange(n) + 0.25) / n
        dirs = np.stack([np.cos(el) * np.cos(phi), np.cos(el) * np.sin(phi), np.full(n, np.sin(el))], axis=1)
        light = Lighting(np.zeros((1, 0)), dirs, np.full((n, 1), 1.0 / n))  # equal sources, total irradiance 1
        img = flag_tr.from_image(light.render(flag, quality=cfg.render_quality))
        fig1_images.append((f"{n} DS", flag_tr.to_image(img)))
        lit = float(np.median(img))  # the lit ground: the same for every n (total irradiance 1)
        shadow_depth.append(float(1.0 - np.min(img[away]) / max(lit, 1e-30)))
        contrast.append(float(np.sqrt(np.mean((img[away] / max(lit, 1e-30) - 1.0) ** 2))))
    # Deepest shadow, 1 − darkest/lit off the pole's own pixels: at most 1/n (each shadow is lit by
    # the other n − 1 sources), less where a thin shadow covers only part of a pixel. RMS contrast
    # of the ground: n disjoint shadows of depth 1/n give σ ∝ 1/√n.
    fig1["shadow_depth"] = shadow_depth
    fig1["contrast_relative"] = [c / max(contrast[0], 1e-30) for c in contrast]
    ring_phi = 2 * np.pi * (np.arange(cfg.ring) + 0.5) / cfg.ring
    ring = np.stack(
        [np.cos(el) * np.cos(ring_phi), np.cos(el) * np.sin(ring_phi), np.full(cfg.ring, np.sin(el))], axis=1
    )
    spectra = []
    for label, X, style in (
        (f"flagpole, {cfg.ring} sources on the 45° ring (Sec. 3)", flag_tr.source_images(ring), "C0-"),
        (f"teacup, {cfg.ring} sources on the 45° ring", fit["teacup"].source_images(ring), "C3-"),
        (f"flagpole, N={cfg.n_directions} over the hemisphere", None, "C0--"),
        (f"teacup, N={cfg.n_directions} over the hemisphere", None, "C3--"),
    ):
        if X is None:
            G = (flag_tr if label.startswith("flagpole") else fit["teacup"]).gram
        else:
            X = X.astype(np.float64)
            G = X.T @ X
        ev = _pca_spectrum(G)
        spectra.append((label, ev, style))
        fig1.setdefault("spectra", {})[label] = {
            "normalised_eigenvalues_first_50": (ev[:50] / ev[0]).tolist(),
            "components_for_90pct": int(np.searchsorted(np.cumsum(ev) / ev.sum(), 0.9) + 1),
            "components_for_99pct": int(np.searchsorted(np.cumsum(ev) / ev.sum(), 0.99) + 1),
        }
    return fig1, fig1_images, spectra


def _pca_spectrum(G):
    """PCA variances (descending, ≥ 0) of images X with Gram G = XᵀX, mean image subtracted."""
    n = G.shape[0]
    J = np.eye(n) - 1.0 / n
    ev = np.linalg.eigvalsh(J @ G @ J)[::-1] / n
    ev = np.clip(ev, 0, None)[: n - 1]  # centring removes one dimension
    return ev


def _photo_like(image, rng, info):
    """A photo-like version of a gray render: exposure, shot + read noise, clipping, 8-bit sRGB.

    Exposure maps the 99.5th percentile to 0.9 of full scale; noise variance on the linear value
    v ∈ [0, 1] is 5e-4·v + (1e-3)² (a camera at a moderate ISO: ~3 code values at mid-gray);
    values are clipped to [0, 1], sRGB-encoded, rounded to 8 bits and decoded back, then divided
    by the exposure.
    """
    v = np.asarray(image, dtype=np.float64)
    exposure = 0.9 / max(float(np.percentile(v, 99.5)), 1e-30)
    lin = v * exposure
    noisy = lin + rng.standard_normal(lin.shape) * np.sqrt(5e-4 * np.clip(lin, 0, None) + 1e-6)
    code = np.round(linear_to_srgb(np.clip(noisy, 0, 1)).astype(np.float64) * 255.0)
    back = srgb_to_linear((code / 255.0).astype(np.float32)).astype(np.float64) / exposure
    info.update(
        {
            "exposure": exposure,
            "shot_noise_var_per_unit": 5e-4,
            "read_noise_sigma": 1e-3,
            "bits": 8,
            "clipped_fraction": float(np.mean(noisy > 1)),
            "rms255_vs_clean": rms255(v, back),
        }
    )
    return back


def _support(x):
    """(count above 1% of the largest, count holding 99% of Σx) of a non-negative vector."""
    x = np.asarray(x, dtype=np.float64)
    top = float(x.max(initial=0.0))
    if top <= 0:
        return 0, 0
    mass = np.cumsum(np.sort(x)[::-1])
    return int(np.sum(x > 0.01 * top)), int(np.searchsorted(mass, 0.99 * mass[-1]) + 1)


def _bisect(f, lo, hi, target, *, rtol=0.01, max_iter=14):
    """x in [lo, hi] with f(x) ≈ target for increasing f, by bisection (f(lo) ≤ target ≤ f(hi) assumed)."""
    n = 0
    mid = 0.5 * (lo + hi)
    while n < max_iter:
        mid = 0.5 * (lo + hi)
        v = f(mid)
        n += 1
        if abs(v - target) <= rtol * target:
            break
        lo, hi = (mid, hi) if v < target else (lo, mid)
    return mid, n


def _l1_vs_l2(basis, b, log):
    """ℓ1 (λ = 0.01, l1_ls) vs non-negative ridge on the reduced problem (Eq. 7), at matched RMS.

    The paper (Sec. 5) tunes "the parameter λ's ... such that the two recoveries have similar
    errors". λ₂ of min ‖A*x − b*‖² + λ₂‖x‖², x ≥ 0 (NNLS on the augmented Gram AᵀA + λ₂I) is
    bisected on log λ₂ to the RMS of the ℓ1 fit. When no λ₂ gets that low (the ridge's best
    RMS is above the ℓ1 fit's), λ₂ is the one with the least RMS and λ₁ is raised instead, by
    bisection, until the ℓ1 fit's RMS matches it; both ℓ1 fits are shown.
    """
    tr = basis.transport
    A, y, scale, m = basis.reduced(b)

    def render(x):
        return basis.lighting(b, x / basis.norms / scale).render_on_grid(tr)

    def l1(lam):
        return l1ls_nonneg(A, y, lam).x

    x1 = l1(_L1_LAMBDA)
    rms1 = rms255(b, render(x1))

    def ridge(log_lam2):
        return nonneg_ridge(A, y, 10.0**log_lam2)

    grid = np.arange(-6.0, 2.01, 1.0)
    grid_rms = np.array([rms255(b, render(ridge(g))) for g in grid])
    i_best = int(np.argmin(grid_rms))
    out = {
        "rms_l1": rms1,
        "lambda_l1": _L1_LAMBDA,
        "x_l1": x1,
        "n_components": m,
        "scale": scale,
        "l2_grid_log10_lambda": grid.tolist(),
        "l2_grid_rms255": grid_rms.tolist(),
    }
    if grid_rms[i_best] <= rms1:
        hi = next((g for g, r in zip(grid[i_best:], grid_rms[i_best:]) if r >= rms1), grid[-1])
        log_lam2, n = _bisect(lambda g: rms255(b, render(ridge(g))), grid[i_best], hi, rms1)
        out.update(matched="l2", bisection_steps=n)
    else:
        log_lam2 = float(grid[i_best])
        x2 = ridge(log_lam2)
        rms2 = rms255(b, render(x2))
        lam_max = 2.0 * float(np.max(A.T @ y))
        log_lam1, n = _bisect(
            lambda g: rms255(b, render(l1(10.0**g))),
            np.log10(_L1_LAMBDA),
            np.log10(max(lam_max, 10 * _L1_LAMBDA)),
            rms2,
            rtol=0.02,
            max_iter=10,
        )
        x1m = l1(10.0**log_lam1)
        out.update(
            matched="l1",
            bisection_steps=n,
            lambda_l1_matched=10.0**log_lam1,
            x_l1_matched=x1m,
            rms_l1_matched=rms255(b, render(x1m)),
        )
        out["support_l1_matched"] = _support(x1m)
    x2 = ridge(log_lam2)
    out.update(
        lambda_l2=10.0**log_lam2,
        x_l2=x2,
        rms_l2=rms255(b, render(x2)),
        support_l1=_support(x1),
        support_l2=_support(x2),
    )
    log(
        f"[paper] fig 2: l1 (lambda 0.01) RMS {rms1:.3f}, support {out['support_l1']}; l2 (lambda2 "
        f"{out['lambda_l2']:.3g}) RMS {out['rms_l2']:.3f}, "
        f"support {out['support_l2']}"
        + (
            f"; l1 matched (lambda {out['lambda_l1_matched']:.3g}) RMS {out['rms_l1_matched']:.3f}, support "
            f"{out['support_l1_matched']}"
            if out["matched"] == "l1"
            else ""
        )
    )
    return out
