r"""Choosing a calibration model for where it will be used: region folds and the one-SE rule.

Random-row cross-validation holds out rows scattered among the training rows, so every held-out
configuration has measured neighbours: it rewards flexibility that does not carry to the rest
of the workspace. *Region* folds hold out blocks of configurations instead:

* :func:`region_folds`: ``k`` clusters of the rows by k-means (k-means++ start, seeded) in
  normalised joint space (each joint divided by its standard deviation over the rows, so a
  prismatic joint in metres and a revolute one in radians count alike); each cluster is one
  fold, so a held-out configuration is typically far from the fitting rows.
* :func:`nearest_distance`: the distance of queries to their nearest reference configuration
  in the same normalised space (the extrapolation distance of the error bound,
  :mod:`~kbmap_torch.calibration.uncertainty`).
* :func:`one_standard_error`: among the candidates whose held-out mean squared score exceeds
  the best one's by at most one standard error of the difference, the one with the fewest
  parameters (Breiman et al. 1984, Hastie et al. 2009 §7.10; here on *paired* differences,
  with the standard error clustered by fold: the rows of one region fold share their error).

Cost: k-means O(iterations · m · k · d); the rest O(m · d) per query block.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["OneSEChoice", "joint_scale", "nearest_distance", "one_standard_error", "region_folds"]

F64 = torch.float64
_KMEANS_ITERATIONS = 100


def joint_scale(theta: Tensor) -> Tensor:
    """``theta (m, d)`` -> ``(d,)`` the per-joint standard deviation (1 where a joint is constant)."""
    if theta.dim() != 2 or theta.shape[0] < 1:
        raise ValueError(f"theta: expected shape (m, d) with m >= 1, got {tuple(theta.shape)}")
    sd = theta.to(F64).std(0, correction=0) if theta.shape[0] > 1 else torch.ones(theta.shape[1])
    return torch.where(sd > 0, sd, torch.ones_like(sd)).to(F64)


def nearest_distance(query: Tensor, reference: Tensor, scale: Tensor) -> Tensor:
    """Distance ``(q,)`` of each ``query (q, d)`` row to its nearest ``reference (r, d)`` row,
    in joint space divided by ``scale (d,)`` (dimensionless; see :func:`joint_scale`)."""
    if reference.shape[0] == 0:
        raise ValueError("reference: needs at least one configuration")
    a = query.to(F64) / scale
    b = reference.to(F64) / scale
    out = torch.empty(a.shape[0], dtype=F64)
    for s in range(0, a.shape[0], 4096):  # bounded memory: (4096, r) distances at a time
        out[s : s + 4096] = torch.cdist(a[s : s + 4096], b).min(1).values
    return out


def region_folds(theta: Tensor, k: int, seed: int = 0) -> list[Tensor]:
    """``k`` folds of the rows of ``theta (m, d)`` as k-means clusters in normalised joint space.

    Returns:
        A list of sorted row-index tensors (the held-out rows of each fold), disjoint, covering
        ``range(m)``; empty clusters are dropped, so there may be fewer than ``k``.

    Raises:
        ValueError: ``k < 2`` or ``m < k``.
    """
    if not isinstance(k, int) or isinstance(k, bool) or k < 2:
        raise ValueError(f"k must be an int >= 2, got {k!r}")
    m = int(theta.shape[0])
    if m < k:
        raise ValueError(f"region_folds: {m} rows cannot make {k} folds")
    x = theta.to(F64) / joint_scale(theta)
    gen = torch.Generator().manual_seed(seed)
    centres = x[torch.randint(m, (1,), generator=gen)]
    for _ in range(1, k):  # k-means++: the next centre with probability ∝ squared distance
        d2 = torch.cdist(x, centres).min(1).values.pow(2)
        p = d2 / d2.sum() if float(d2.sum()) > 0 else torch.full((m,), 1.0 / m, dtype=F64)
        centres = torch.cat([centres, x[torch.multinomial(p, 1, generator=gen)]])
    label = torch.cdist(x, centres).argmin(1)
    for _ in range(_KMEANS_ITERATIONS):
        centres = torch.stack(
            [x[label == j].mean(0) if bool((label == j).any()) else centres[j] for j in range(k)]
        )
        new = torch.cdist(x, centres).argmin(1)
        if bool((new == label).all()):
            break
        label = new
    return [(label == j).nonzero()[:, 0] for j in range(k) if bool((label == j).any())]


@dataclass(frozen=True)
class OneSEChoice:
    """The outcome of :func:`one_standard_error`.

    Attributes:
        chosen: index of the chosen candidate; best: index of the lowest mean score.
        differences: ``(c,)`` mean squared score minus the best's (the units of the scores²).
        standard_errors: ``(c,)`` the clustered standard error of each difference.
    """

    chosen: int
    best: int
    differences: Tensor
    standard_errors: Tensor


def one_standard_error(
    squared_scores: Sequence[Tensor], n_parameters: Sequence[int], clusters: Tensor
) -> OneSEChoice:
    r"""The fewest-parameter candidate within one standard error of the best.

    Args:
        squared_scores: per candidate ``(n,)`` the held-out squared score of each row
            (position error² + (ℓ · rotation error)², any unit), the same rows for all.
        n_parameters: per candidate its number of free parameters.
        clusters: ``(n,)`` integer cluster of each row (its fold; each row its own cluster
            when the rows are independent).

    The difference of candidate ``c`` to the best ``b`` is ``D = mean(s_c - s_b)``; its
    standard error, clustered: ``SE² = G / (G - 1) · Σ_g (Σ_{i∈g} (s_c - s_b)_i - n_g D)² / n²``
    over the ``G`` clusters. ``c`` qualifies when ``D ≤ SE``; of those the fewest parameters
    win (ties: the lower mean score).
    """
    if len(squared_scores) != len(n_parameters) or not squared_scores:
        raise ValueError("squared_scores and n_parameters: one entry per candidate, at least one")
    s = torch.stack([t.to(F64) for t in squared_scores])  # (c, n)
    n = s.shape[1]
    if clusters.shape != (n,):
        raise ValueError(f"clusters: expected shape ({n},), got {tuple(clusters.shape)}")
    mean = s.mean(1)
    best = int(mean.argmin())
    diff = s - s[best]
    dmean = diff.mean(1)
    groups = torch.unique(clusters)
    g = int(groups.numel())
    sums = torch.stack([diff[:, clusters == c].sum(1) for c in groups], 1)  # (c, G)
    sizes = torch.stack([(clusters == c).sum() for c in groups]).to(F64)
    resid = sums - sizes * dmean[:, None]
    se = (resid.pow(2).sum(1) * (g / max(g - 1, 1))).sqrt() / n
    ok = [i for i in range(s.shape[0]) if float(dmean[i]) <= float(se[i])]
    chosen = min(ok, key=lambda i: (n_parameters[i], float(mean[i])))
    return OneSEChoice(chosen, best, dmean, se)
