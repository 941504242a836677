"""Parameter learning by a pair of Kalman filters (Sect. 3.2, Eq. 44-54).

Parameters follow a random walk and are observed through the network output. Every function
here is pure: it returns proposed new arrays and never mutates its arguments, so the caller
can reject a step whose numbers are not finite and keep its state unchanged.

* Weight KF (Eq. 52-54), linear: each output row w_k of W sees the regressor φ, and all
  outputs share one covariance P_w (u×u) because they share φ. Scalar innovation variance
  s = R + φᵀP_wφ; gain k = P_wφ/s; W ← W + e kᵀ; P_w ← P_w − (P_wφ)(P_wφ)ᵀ/s + Q.
* Premise EKF (Eq. 48-50), nonlinear, over δ = centres and widths. The Jacobian block of
  rule j is rank one, G_j = w_j g_jᵀ (see :mod:`wmmd.fnn.network`).

  - ``decoupled`` (default): one 2r×2r covariance block per rule, cross-rule covariances
    neglected (Puskorius-Feldkamp decoupled EKF). All blocks share the innovation
    covariance A = R·I + Σ_j G_j P_j G_jᵀ = R·I + Σ_j s_j w_j w_jᵀ with s_j = g_jᵀP_jg_j.
    With h_j = P_j g_j: δ_j ← δ_j + h_j (w_jᵀA⁻¹e) and P_j ← P_j − (w_jᵀA⁻¹w_j) h_j h_jᵀ + Q.
    Cost O(u·r² + m³ + u·m²).
  - ``global``: one (2ur)² covariance, the textbook EKF, O((u·r)²·m) — for comparison.

Process noise: Q is added every step (the random walk). With ``q_firing_scaled`` the
caller scales it per rule by :func:`firing_scale`, so a rule that does not fire gains no
variance while it learns nothing (no wind-up to the caps on rules rarely visited).

Downdates are written as P − v vᵀ with v = h·√scale so that symmetry holds exactly; variances
above their bound are scaled down symmetrically (P ← DPD), which keeps P positive semidefinite.
"""

from __future__ import annotations

import logging

import numpy as np

from wmmd.fnn.network import Array

logger = logging.getLogger(__name__)


def bound_variances(P: Array, p_max: float) -> Array:
    """Scale rows and columns of P (n×n or a stack u×n×n) so no variance exceeds p_max."""
    diag = np.diagonal(P, axis1=-2, axis2=-1)
    if not (diag > p_max).any():
        return P
    d = np.sqrt(np.minimum(1.0, p_max / np.maximum(diag, 1e-300)))
    scaled: Array = P * (d[..., :, None] * d[..., None, :])
    return scaled


def firing_scale(phi: Array) -> Array:
    """Per-rule factor on Q: the firing φ (u,) normalised to the most excited rule's,
    φ_j / max_k φ_k ∈ [0, 1] (that rule gets the full Q); all zeros when nothing fires."""
    peak = float(np.max(phi, initial=0.0))
    return phi / peak if peak > 0.0 else np.zeros_like(phi)


def weight_step(
    W: Array, P: Array, phi: Array, e: Array, r: float, q: float | Array, p_max: float
) -> tuple[Array, Array]:
    """One weight-KF step for innovation e (m,); returns the proposed (W, P_w).

    ``q``: the process noise per weight, one for all or one per rule (u,), output units²."""
    h = P @ phi
    s = r + max(float(phi @ h), 0.0)
    W_new = W + np.outer(e, h / s)
    v = h / np.sqrt(s)
    P_new = P - np.outer(v, v)
    P_new.flat[:: P_new.shape[0] + 1] += q
    return W_new, bound_variances(P_new, p_max)


def decoupled_premise_gain(
    P: Array, g: Array, W: Array, e: Array, r: float
) -> tuple[Array, Array]:
    """Correction and downdate vectors of one decoupled premise-EKF step.

    P (u×2r×2r) covariance blocks, g (u×2r) Jacobian factors, W (m×u) weights, e (m,)
    innovation. Returns (Δδ, v), both u×2r: δ_j ← δ_j + Δδ_j and P_j ← P_j − v_j v_jᵀ + Q
    (see :func:`downdate_blocks`). Only small arrays are allocated.
    """
    h = np.matmul(P, g[:, :, None])[:, :, 0]
    s = np.maximum(np.einsum("ja,ja->j", g, h), 0.0)
    A = (W * s) @ W.T
    A.flat[:: A.shape[0] + 1] += r
    sol = np.linalg.solve(A, np.column_stack([e, W]))
    alpha = W.T @ sol[:, 0]
    beta = np.maximum(np.einsum("kj,kj->j", W, sol[:, 1:]), 0.0)
    return h * alpha[:, None], h * np.sqrt(beta)[:, None]


def downdate_blocks(P: Array, v: Array, q: float | Array, p_max: float, work: Array) -> None:
    """In place: P_j ← P_j − v_j v_jᵀ + q_j·I, then bound the variances (u×2r×2r stack);
    ``q`` one process noise for all blocks or one per block (u,). ``work``: scratch of P's
    shape, overwritten (a caller's preallocated buffer: no u×2r×2r temporary per step)."""
    np.einsum("ja,jb->jab", v, v, out=work)
    np.subtract(P, work, out=P)
    idx = np.arange(P.shape[1])
    P[:, idx, idx] += np.asarray(q)[..., None]
    diag = P[:, idx, idx]
    hot = np.flatnonzero((diag > p_max).any(axis=1))  # blocks with a variance too large
    if hot.size == 0:
        return
    d = np.sqrt(np.minimum(1.0, p_max / np.maximum(diag[hot], 1e-300)))
    dd = np.einsum("ja,jb->jab", d, d, out=work[: hot.size])
    if hot.size == P.shape[0]:
        np.multiply(P, dd, out=P)  # d_a·d_b is commutative: symmetry stays exact
    else:
        P[hot] *= dd  # the other blocks' d is 1: P·1 = P, so they are left as they are


def global_premise_step(
    delta: Array, P: Array, G: Array, e: Array, r: float, q: float | Array, p_max: float
) -> tuple[Array, Array]:
    """One global premise-EKF step over all premise parameters.

    delta (n,) flattened premise parameters, P (n×n), G (m×n) the full Jacobian ∂y/∂δ,
    e (m,) innovation, q the process noise (one for all or one per parameter, (n,)).
    Returns the proposed (delta, P); NaN when the innovation covariance is not positive
    definite, so that the caller's finiteness check rejects the step.
    """
    GP = G @ P
    A = GP @ G.T
    A.flat[:: A.shape[0] + 1] += r
    try:
        L = np.linalg.cholesky(A)
    except np.linalg.LinAlgError:
        return np.full_like(delta, np.nan), P
    B = np.linalg.solve(L, GP)
    delta_new = delta + B.T @ np.linalg.solve(L, e)
    P_new = P - B.T @ B
    P_new = 0.5 * (P_new + P_new.T)  # B.T @ B is not bit-exactly symmetric
    P_new.flat[:: P_new.shape[0] + 1] += q
    return delta_new, bound_variances(P_new, p_max)
