"""Small numerical helpers shared by the models: log-space normalisation,
smoothed histograms, Gaussians and confusion tables."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def log_normalise(logp: np.ndarray, axis: int = -1) -> np.ndarray:
    """Subtract logsumexp along ``axis`` so that exp(result) sums to 1."""
    m = np.max(logp, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    return logp - (m + np.log(np.sum(np.exp(logp - m), axis=axis, keepdims=True)))


def entropy_bits(p: np.ndarray, axis: int = -1) -> np.ndarray:
    """Shannon entropy −Σ p log2 p along ``axis`` (0 log 0 = 0)."""
    p = np.asarray(p, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(p > 0, p * np.log2(np.where(p > 0, p, 1.0)), 0.0)
    return -np.sum(terms, axis=axis)


def confusion(true: Sequence[str], pred: Sequence[str], labels: Sequence[str]) -> np.ndarray:
    """Counts (n_labels, n_labels): rows = true label, columns = predicted label."""
    index = {lab: i for i, lab in enumerate(labels)}
    out = np.zeros((len(labels), len(labels)), dtype=np.int64)
    for t, p in zip(true, pred):
        out[index[t], index[p]] += 1
    return out


def format_confusion(table: np.ndarray, labels: Sequence[str]) -> str:
    """A text table with row (true) and column (predicted) labels."""
    width = max(8, *(len(lab) for lab in labels)) + 1
    head = "true \\ pred".ljust(width) + "".join(lab.rjust(width) for lab in labels)
    rows = [lab.ljust(width) + "".join(str(v).rjust(width) for v in row) for lab, row in zip(labels, table)]
    acc = np.trace(table) / max(table.sum(), 1)
    return "\n".join([head, *rows, f"accuracy {acc:.3f} ({np.trace(table)}/{table.sum()})"])


def gaussian_logpdf(x: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """log N(x; mean, cov) for rows of ``x`` (n, d) -> (n,). ``cov`` must be positive definite."""
    x = np.atleast_2d(np.asarray(x, dtype=np.float64))
    d = x.shape[1]
    chol = np.linalg.cholesky(cov)
    z = np.linalg.solve(chol, (x - mean).T)
    maha = np.sum(z * z, axis=0)
    logdet = 2.0 * np.sum(np.log(np.diag(chol)))
    return -0.5 * (maha + logdet + d * np.log(2 * np.pi))
