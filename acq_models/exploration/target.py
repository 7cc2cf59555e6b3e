"""pi_tar: the next touch target (eq 7.16).

The score of a cell is the sum of the log factors
log Beta(I; 1, 2.5) + log Beta(U; 4, 1) + log Beta(S; 3, 1) + log F, a plain
product with no weights; P(t) and P(O) are uniform. Each term can be
switched off (it becomes uniform: its log factor is dropped). The next cell
is the MAP, ties to the first cell in row-major order, or at random.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from acq_common.errors import ModelError

from ..stats import log_normalise
from .beta import BETA_EPS, beta_logpdf
from .icp import ICP_RHO_CM, L_BETA, MIN_PATH_POINTS, ShapeMatch, match_templates
from .inhibition import IOR_ALPHA, IOR_BETA, inhibition
from .saliency import saliency
from .shape_prior import GMM_SIGMA_CM, SHAPE_LAMBDA, shape_factor
from .uncertainty import uncertainty

TERMS = ("R", "S", "I", "U")  # shape, saliency, inhibition, uncertainty
TERM_NAMES = {"R": "shape", "S": "saliency", "I": "inhibition", "U": "uncertainty"}
TIES = ("first", "random")


def parse_terms(items) -> frozenset[str]:
    """Term letters (or names) -> a set of letters; ModelError for an unknown one."""
    by_name = {v: k for k, v in TERM_NAMES.items()}
    out = set()
    for item in items or ():
        key = by_name.get(item.lower(), item.upper())
        if key not in TERMS:
            raise ModelError(f"unknown term {item!r}: the terms are {', '.join(f'{k} ({v})' for k, v in TERM_NAMES.items())}")
        out.add(key)
    return frozenset(out)


@dataclass(frozen=True)
class TargetConfig:
    """Which terms are on and every parameter of pi_tar and pi_obj."""

    use_R: bool = True
    use_S: bool = True
    use_I: bool = True
    use_U: bool = True
    ior_alpha: float = IOR_ALPHA
    ior_beta: float = IOR_BETA
    beta_I: tuple[float, float] = (1.0, 2.5)
    beta_U: tuple[float, float] = (4.0, 1.0)
    beta_S: tuple[float, float] = (3.0, 1.0)
    beta_L: tuple[float, float] = L_BETA
    eps: float = BETA_EPS
    saliency_mode: str = "masked"
    icp_rho_cm: float = ICP_RHO_CM
    gmm_sigma_cm: float = GMM_SIGMA_CM
    shape_lambda: float = SHAPE_LAMBDA
    min_path_points: int = MIN_PATH_POINTS
    ties: str = "first"

    def __post_init__(self) -> None:
        if self.ties not in TIES:
            raise ModelError(f"ties must be one of {', '.join(TIES)}, not {self.ties!r}")

    @classmethod
    def without(cls, terms=(), **options) -> "TargetConfig":
        """The full model with ``terms`` (letters R, S, I, U or names) switched off."""
        off = parse_terms(terms)
        switches: dict[str, Any] = {f"use_{t}": t not in off for t in TERMS}
        return cls(**switches, **options)

    @property
    def off(self) -> tuple[str, ...]:
        return tuple(t for t in TERMS if not getattr(self, f"use_{t}"))


@dataclass
class TargetResult:
    """One decision: the factor maps (ny, nx; None when the term is off), the score, the posterior, the choice."""

    inhibition: np.ndarray | None
    uncertainty: np.ndarray | None
    saliency: np.ndarray | None
    shape: np.ndarray | None
    score: np.ndarray
    next_cell: int  # flat index, row-major
    match: ShapeMatch | None = None
    extra: dict = field(default_factory=dict)

    @property
    def attention(self) -> np.ndarray:
        """The posterior over cells P(O | t, s, i, u, R), normalised (ny, nx)."""
        return np.exp(log_normalise(self.score.ravel())).reshape(self.score.shape)


def choose(score: np.ndarray, ties: str, rng: np.random.Generator | None) -> int:
    """Flat index of the maximum; ties to the first in row-major order, or uniformly at random."""
    flat = score.ravel()
    if ties == "first":
        return int(np.argmax(flat))
    if rng is None:
        raise ModelError("random ties need a random generator")
    best = np.flatnonzero(flat >= flat.max())
    return int(best[rng.integers(len(best))])


def decide(posterior: np.ndarray, explored: np.ndarray, current: int, path_xy: np.ndarray, centres: np.ndarray,
           templates: dict, target: int, d_max: float, cfg: TargetConfig, rng: np.random.Generator | None = None) -> TargetResult:
    """pi_obj and pi_tar on the grid posterior (ny, nx, M): the scored cells and the next one.

    ``current`` is the flat index of the probed cell, ``path_xy`` the probed
    cell centres so far (cm), ``centres`` every cell's centre (ny*nx, 2),
    ``target`` the task's material index.
    """
    shape = explored.shape
    score = np.zeros(shape)
    i_map = u_map = s_map = f_map = None
    match = None
    if cfg.use_I:
        dist = np.hypot(*(centres - centres[current]).T).reshape(shape)
        i_map = inhibition(dist, d_max, alpha=cfg.ior_alpha, beta=cfg.ior_beta)
        score += beta_logpdf(i_map, *cfg.beta_I, eps=cfg.eps)
    if cfg.use_U:
        u_map = uncertainty(posterior)
        score += beta_logpdf(u_map, *cfg.beta_U, eps=cfg.eps)
    if cfg.use_S:
        s_map = saliency(posterior[..., target], explored, mode=cfg.saliency_mode)
        score += beta_logpdf(s_map, *cfg.beta_S, eps=cfg.eps)
    if cfg.use_R and len(path_xy) >= cfg.min_path_points and templates:
        match = match_templates(path_xy, templates, rho_cm=cfg.icp_rho_cm, beta_ab=cfg.beta_L)
        f_map = shape_factor(centres, match.registered, match.posterior, sigma_cm=cfg.gmm_sigma_cm, lam=cfg.shape_lambda).reshape(shape)
        score += np.log(f_map)
    return TargetResult(i_map, u_map, s_map, f_map, score, choose(score, cfg.ties, rng), match)
