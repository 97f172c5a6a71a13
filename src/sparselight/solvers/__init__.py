"""Solvers: the l1_ls interior-point method of Kim et al. (2007), Gram-form NNLS and lasso, the SDP plumbing.

NNLS and lasso share one active set.
"""

from .l1ls import L1LSResult, kkt_violation, l1ls_nonneg
from .nnls import NNLSResult, nnls, nnls_gram, nonneg_ridge

__all__ = ["l1ls_nonneg", "L1LSResult", "kkt_violation", "nnls_gram", "nnls", "NNLSResult", "nonneg_ridge"]
