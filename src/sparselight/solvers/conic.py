"""Conic programs through cvxpy: the one place the SDP and Haar baselines meet their solvers.

cvxpy is imported lazily (`cvxpy`), so that the other methods never pay its import time; a
problem is solved by Clarabel (interior point) and, if that fails, by SCS (first order) with
tightened settings (`solve_conic`).
"""

import warnings

__all__ = ["cvxpy", "solve_conic"]

# Statuses cvxpy reports for a usable solution; anything else is a failure.
_OK_STATUSES = ("optimal", "optimal_inaccurate")
# SCS (first order) needs tighter settings than cvxpy's defaults to be a useful fallback.
_SCS_SETTINGS = {"eps_abs": 1e-7, "eps_rel": 1e-7, "max_iters": 50000}


def cvxpy():
    """The cvxpy module, or an ImportError that says what to install."""
    try:
        import cvxpy as cp
    except ImportError as exc:  # pragma: no cover - cvxpy is a declared dependency
        raise ImportError(
            "the 'sdp' and 'haar' methods need cvxpy with Clarabel or SCS: pip install cvxpy clarabel"
        ) from exc
    return cp


def solve_conic(problem, solver, what):
    """Solve a cvxpy problem with ``solver`` ("auto": Clarabel, then SCS if that fails).

    Parameters
    ----------
    problem : cvxpy.Problem
    solver : {"auto", "clarabel", "scs"}
    what : str
        Names the problem in the error message.

    Returns
    -------
    used, status : str
        The solver that succeeded and the cvxpy status ("optimal" or "optimal_inaccurate").

    Raises
    ------
    RuntimeError
        When no solver returns a usable solution; the message names each solver tried and its outcome.
    """
    cp = cvxpy()
    names = {"clarabel": "CLARABEL", "scs": "SCS"}
    tries = ["clarabel", "scs"] if solver == "auto" else [solver]
    failures = []
    for name in tries:
        if names[name] not in cp.installed_solvers():
            failures.append(f"{name}: not installed")
            continue
        kwargs = _SCS_SETTINGS if name == "scs" else {}
        try:
            with warnings.catch_warnings():
                # cvxpy warns about inaccurate solutions; the status is recorded instead.
                warnings.simplefilter("ignore", UserWarning)
                problem.solve(solver=names[name], warm_start=False, **kwargs)  # no state from an earlier channel
        except cp.error.SolverError as exc:
            failures.append(f"{name}: {exc}")
            continue
        if problem.status in _OK_STATUSES:
            return name, problem.status
        failures.append(f"{name}: status {problem.status!r}")
    raise RuntimeError(f"{what} failed: " + "; ".join(failures))
