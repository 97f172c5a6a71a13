"""What the experiments share: configuration, the compared methods, a fit runner, probes, caches, timings."""

import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io import atomic_write
from ..transport import default_cache_dir

__all__ = [
    "ExperimentConfig",
    "FitRunner",
    "StepTimer",
    "available_methods",
    "cache_folder",
    "cached_render",
    "cpu_count",
    "fit_seconds",
    "floored",
    "loadavg",
    "probe_folder",
    "span_floor_image",
    "ENV_FLOOR",
]

# Mitsuba's envmap needs radiance ≥ 0; resampling a map with exact zeros next to very bright
# texels (interior.exr) can leave round-off of −1e-14 × max. Lifting every texel to 1e-9 × the
# map's maximum removes that and changes the power by < 1e-9 relative; the same floored map lights
# the transport, so truth and model see the same probe.
ENV_FLOOR = 1e-9


def floored(env):
    """The probe (H, W, 3) as float32 with every texel lifted to at least ENV_FLOOR × its maximum."""
    env = np.asarray(env, dtype=np.float32)
    return np.maximum(env, ENV_FLOOR * float(env.max()))


@dataclass(frozen=True)
class ExperimentConfig:
    """The settings every experiment has; each experiment's config adds its own.

    Attributes
    ----------
    quick : bool
        The smoke-test run (CI) rather than the full one.
    size : int
        Image side, pixels.
    n_directions : int
        N of the fitting transport.
    spp : int
        Sub-pixel samples of the fitting transport.
    mitsuba_spp : int
        Samples per pixel of the Mitsuba renders.
    fig13_ks : tuple of int
        The source counts of Fig. 13.
    """

    quick: bool
    size: int
    n_directions: int
    spp: int
    mitsuba_spp: int
    fig13_ks: tuple

    @property
    def render_quality(self):
        """`Lighting.render`'s quality for the images of recovered lightings: draft in the smoke test."""
        return "draft" if self.quick else "default"


def available_methods(log, tag):
    """The compared methods that import, and what happened to each: ([(label, name, params)], {label: info}).

    The methods are `sparselight.methods.comparison()`. A method that fails to import (an optional
    dependency missing, ...) is recorded as unavailable and left out, so one broken method does
    not stop an experiment.
    """
    from ..methods import comparison, method_class

    methods, info = [], {}
    for label, name, params in comparison():
        try:
            method_class(name)
        except Exception as exc:  # noqa: BLE001 - any import failure makes the method unavailable
            info[label] = {
                "name": name,
                "params": params,
                "status": "unavailable",
                "reason": f"{type(exc).__name__}: {exc}",
            }
            log(f"[{tag}] method {label}: unavailable ({type(exc).__name__}: {exc})")
            continue
        methods.append((label, name, params))
        info[label] = {"name": name, "params": params, "status": "available"}
    return methods, info


class FitRunner:
    """Fits methods, times them, optionally keeps each label within a time budget, never lets one crash the run.

    Parameters
    ----------
    log : callable
        Receives a line per failure.
    tag : str
        Prefix of the log lines (``[tag]``).
    budget_s : float, optional
        Wall-clock seconds per label: once a label has used them, its further fits are skipped.

    Attributes
    ----------
    used : dict label -> seconds
    last : dict label -> seconds of the last fit
    skipped : dict label -> count
    failures : dict label -> list of messages
    """

    def __init__(self, log, tag, budget_s=None):
        self.log = log
        self.tag = tag
        self.budget_s = budget_s
        self.used, self.last, self.skipped, self.failures = {}, {}, {}, {}

    def fit(self, label, method, transport, image):
        """(Lighting or None, status): status 'ok', 'skipped (...)' or 'failed: ...'."""
        used, last = self.used.get(label, 0.0), self.last.get(label, 0.0)
        if self.budget_s is not None and used > 0 and used + last > self.budget_s:
            self.skipped[label] = self.skipped.get(label, 0) + 1
            return None, f"skipped (time budget {self.budget_s:.0f} s per method used up: {used:.0f} s so far)"
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # solver chatter; failures are caught below
                lighting = method.fit(transport, image)
        except Exception as exc:  # a method's failure is a result, not a crash
            self.failures.setdefault(label, []).append(f"{type(exc).__name__}: {exc}")
            self.log(f"[{self.tag}]   {label}: FAILED ({type(exc).__name__}: {exc})")
            return None, f"failed: {type(exc).__name__}: {exc}"
        finally:
            dt = time.perf_counter() - t0
            self.used[label] = used + dt
            self.last[label] = dt
        return lighting, "ok"


def fit_seconds(lighting):
    """(total, solve) seconds of a fit, from the Lighting's ``*_s`` timings."""
    t = {k: float(v) for k, v in lighting.timings.items() if isinstance(v, (int, float)) and k.endswith("_s")}
    return float(sum(t.values())), float(t.get("solve_s", 0.0))


class StepTimer:
    """``step(name)`` adds the seconds since the previous call (or creation) to ``steps[name]``."""

    def __init__(self):
        self.steps = {}
        self._tick = time.perf_counter()

    def __call__(self, name):
        now = time.perf_counter()
        self.steps[name] = self.steps.get(name, 0.0) + now - self._tick
        self._tick = now


def probe_folder(probes):
    """Where the experiment's probes come from: (folder or None, how it was chosen).

    ``probes`` given: that folder ("given"; an `InputError` when it does not exist). Else
    ``../shared/probes`` beside the repository when it exists ("shared"), else None: the bundled
    256×128 copies ("bundled").
    """
    if probes is not None:
        folder = Path(probes)
        if not folder.is_dir():
            raise InputError(f"probe folder {folder} does not exist")
        return folder, "given"
    shared = Path(__file__).resolve().parents[3] / ".." / "shared" / "probes"
    if shared.is_dir():
        return shared.resolve(), "shared"
    return None, "bundled"


def cache_folder(cache, sub=None):
    """The experiment's render cache folder.

    None for ``cache`` False/None, else the transport cache folder (or ``cache``), / ``sub``.
    """
    if cache is False or cache is None:
        return None
    folder = default_cache_dir() if cache is True else Path(cache)
    return folder / sub if sub else folder


def cached_render(path, shape, render, what):
    """(image, cached): the (H, W, 3) float32 image at ``path`` (.npy) when it is usable, else ``render()``.

    A cache entry of the wrong shape or with non-finite values is re-rendered with a warning; a new
    render is stored atomically. ``path`` None: no cache. ``what`` names the entry in the warning.
    """
    if path is not None and path.is_file():
        try:
            img = np.load(path, allow_pickle=False)
            if img.shape == shape and np.all(np.isfinite(img)):
                return img.astype(np.float32), True
            raise ValueError(f"shape {img.shape} or non-finite values")
        except (OSError, ValueError) as exc:
            warnings.warn(
                f"{what} cache entry {path.name} is unusable ({exc}); re-rendering", RuntimeWarning, stacklevel=3
            )
    img = np.asarray(render(), dtype=np.float32)
    if path is not None:

        def write(tmp):
            with open(tmp, "wb") as f:
                np.save(f, img)

        atomic_write(path, write)
    return img, False


def span_floor_image(transport, b):
    """The least-squares image T x of b (d,) over any real x (N,): a lower bound for every method on this grid.

    `HarmonicProjection.span_weights`, rendered: (d,) float64.
    """
    return transport.render_weights(transport.projection.span_weights(transport.adjoint(b)))


def cpu_count():
    """The CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count()


def loadavg():
    """The 1, 5 and 15 minute load averages (zeros where the platform has none)."""
    try:
        return [float(x) for x in os.getloadavg()]
    except OSError:  # pragma: no cover - not available
        return [0.0, 0.0, 0.0]
