"""DvD diversity (Parker-Holder et al. 2020, Diversity via Determinants), as paper 000 uses it.

Each of the N actors is embedded by its deterministic actions on the same M observations,
``e_i = (c_a·tanh μ_i(s_1), …, c_a·tanh μ_i(s_M)) ∈ R^{M·D}``. The squared-exponential kernel

    K_ij = exp(−‖e_i − e_j‖² / 2)

is a correlation matrix (K_ii = 1, positive semi-definite), so det K ∈ [0, 1]: it is 1 when the
embeddings are mutually far apart and tends to 0 as any two coincide. The diversity loss is

    L_div = −log det(K + ε·I)

(ε = ``jitter``, ``SACConfig.dvd_jitter``: when actors start alike K is near-singular and log det
diverges). L_div ≥ −N·log(1+ε)
≈ 0; minimising it spreads the actors' actions apart. The actors' step minimises
Σ_i L_actor,i + λ·L_div in one optimiser; λ = 0 gives the non-diverse ensemble.
"""

from __future__ import annotations

import torch


def kernel_matrix(embeddings: torch.Tensor) -> torch.Tensor:
    """Return K_ij = exp(−‖e_i − e_j‖² / 2) for embeddings ``[N, M]``, float64 ``[N, N]``.

    The kernel is computed in float64 because, for near-identical actors, 1 − K_ij is tiny and
    float32 would round it away before the log-determinant sees it.
    """
    if embeddings.ndim != 2:
        raise ValueError(
            f"embeddings must be [members, features], got shape {tuple(embeddings.shape)}"
        )
    e = embeddings.to(torch.float64)
    sq_dist = (e.unsqueeze(0) - e.unsqueeze(1)).pow(2).sum(-1)
    return torch.exp(-0.5 * sq_dist)


def diversity_loss(embeddings: torch.Tensor, jitter: float) -> torch.Tensor:
    """Return L_div = −log det(K + ε·I) for embeddings ``[N, M]`` (float32 scalar, differentiable).

    Args:
        embeddings: one row per actor, its deterministic actions on the shared observations.
        jitter: ε added to the diagonal; must be positive.

    Returns:
        The scalar loss; 0-dimensional, same dtype as ``embeddings``.
    """
    if jitter <= 0.0:
        raise ValueError(f"jitter must be positive, got {jitter}")
    kernel = kernel_matrix(embeddings)
    eye = torch.eye(kernel.shape[0], dtype=kernel.dtype, device=kernel.device)
    # K + εI is symmetric positive definite, so Cholesky gives log det = 2 Σ log diag(L) stably.
    chol = torch.linalg.cholesky(kernel + jitter * eye)
    log_det = 2.0 * torch.log(torch.diagonal(chol)).sum()
    return (-log_det).to(embeddings.dtype)
