"""The paper's experiments, reproducible from one command (``sparselight experiment paper``)."""

import time
import warnings

import numpy as np


def available_methods(log, tag):
    """The compared methods that import, and what happened to each: ([(label, name, params)], {label: info}).

    A method that fails to import (an optional dependency missing, ...) is recorded as unavailable
    and left out, so one broken method does not stop an experiment.
    """
    from ..demo import comparison
    from ..methods import method_class

    methods, info = [], {}
    for label, name, params in comparison():
        try:
            method_class(name)
        except Exception as exc:  # noqa: BLE001 - any import failure makes the method unavailable
            info[label] = {"name": name, "params": params, "status": "unavailable", "reason": f"{type(exc).__name__}: {exc}"}
            log(f"[{tag}] method {label}: unavailable ({type(exc).__name__}: {exc})")
            continue
        methods.append((label, name, params))
        info[label] = {"name": name, "params": params, "status": "available"}
    return methods, info


class StepTimer:
    """``step(name)`` adds the seconds since the previous call (or creation) to ``steps[name]``."""

    def __init__(self):
        self.steps = {}
        self._tick = time.perf_counter()

    def __call__(self, name):
        now = time.perf_counter()
        self.steps[name] = self.steps.get(name, 0.0) + now - self._tick
        self._tick = now


def cached_render(path, shape, render, what):
    """(image, cached): the (H, W, 3) float32 image at ``path`` (.npy) when it is usable, else ``render()``.

    A cache entry of the wrong shape or with non-finite values is re-rendered with a warning; a new
    render is stored atomically. ``path`` None: no cache. ``what`` names the entry in the warning.
    """
    from ..io import atomic_write

    if path is not None and path.is_file():
        try:
            img = np.load(path, allow_pickle=False)
            if img.shape == shape and np.all(np.isfinite(img)):
                return img.astype(np.float32), True
            raise ValueError(f"shape {img.shape} or non-finite values")
        except (OSError, ValueError) as exc:
            warnings.warn(f"{what} cache entry {path.name} is unusable ({exc}); re-rendering", RuntimeWarning, stacklevel=3)
    img = np.asarray(render(), dtype=np.float32)
    if path is not None:
        def write(tmp):
            with open(tmp, "wb") as f:
                np.save(f, img)

        atomic_write(path, write)
    return img, False
