"""Illumination-recovery methods behind one interface, and the registry that feeds the CLI and experiments."""

from importlib import import_module

from ..errors import InputError

__all__ = ["METHODS", "COMPARISON", "comparison", "get_method", "method_class", "method_names"]

# name -> "module:Class"; imported on first use so that an optional solver's import cost is paid only when used.
METHODS = {
    "sh": "sparselight.methods.sh:SHMethod",
    "nnl": "sparselight.methods.nnl:NNLMethod",
    "sdp": "sparselight.methods.sdp:SDPMethod",
    "haar": "sparselight.methods.haar:HaarMethod",
    "paper": "sparselight.methods.paper:PaperMethod",
    "sparse": "sparselight.methods.sparse:SparseMethod",
    "robust": "sparselight.methods.robust:RobustMethod",
}


def method_names():
    return list(METHODS)


def method_class(name):
    if name not in METHODS:
        raise InputError(f"unknown method {name!r}; choose one of {', '.join(METHODS)}")
    module, cls = METHODS[name].split(":")
    return getattr(import_module(module), cls)


def get_method(name, **params):
    """An instance of the method registered as ``name`` with the given hyper-parameters."""
    return method_class(name)(**params)


# The comparison of the paper's Tables 1–3 (Sec. 6.1.2): (label, method name, hyper-parameters).
# One parameter set for every scene and probe; the demo and the experiments loop over it.
COMPARISON = [
    ("SH", "sh", {}),
    ("NNL (100 DS)", "nnl", {"max_sources": 100}),
    ("NNL (300 DS)", "nnl", {"max_sources": 300}),
    ("SDP", "sdp", {}),
    ("Haar", "haar", {}),
    ("paper", "paper", {}),
]


def comparison():
    """What the demo and the experiments compare: the paper's `COMPARISON`, then our `sparse`."""
    return COMPARISON + [("sparse", "sparse", {})]
