"""The fuzzy neural network of Sect. 2.2: Gaussian memberships, product T-norm, TSK-0 output.

All functions work on normalised inputs z ∈ [-1, 1]^r (see :func:`normalise`). For u rules,
r inputs and m outputs the parameters are centres ``C`` (u×r), widths ``S`` (u×r) and
weights ``W`` (m×u). Rule j fires with

    φ_j = exp(−Σ_i a_ij²),   a_ij = (z_i − c_ij) / σ_ij          (Eq. 3-4)

and the output is y = W φ (Eq. 5-7). The premise parameters of rule j are ordered
``[c_1j … c_rj, σ_1j … σ_rj]`` (2r values).

Jacobian (replaces the garbled Eq. 51). With ∂φ_j/∂c_ij = φ_j·2a_ij/σ_ij and
∂φ_j/∂σ_ij = φ_j·2a_ij²/σ_ij, and y_k = Σ_j w_kj φ_j:

    ∂y_k/∂c_ij = w_kj · φ_j · 2 a_ij / σ_ij,    ∂y_k/∂σ_ij = w_kj · φ_j · 2 a_ij² / σ_ij.

So rule j's block of the Jacobian is the rank-one m×2r matrix G_j = w_j g_jᵀ with
g_j = φ_j·[2a_j/σ_j, 2a_j²/σ_j]; only rule j's own parameters move φ_j.
"""

from __future__ import annotations

import logging

import numpy as np
import numpy.typing as npt

logger = logging.getLogger(__name__)

Array = npt.NDArray[np.float64]


def normalise(x: Array, low: Array, high: Array, clip: float) -> Array:
    """Map x from [low, high] to [-1, 1] per dimension, clipped to ±clip."""
    z = (2.0 * x - (high + low)) / (high - low)
    return np.clip(z, -clip, clip)


def firing(z: Array, C: Array, S: Array) -> tuple[Array, Array]:
    """Rule firing strengths φ (u,) and the scaled offsets a = (z − c)/σ (u×r)."""
    a = (z - C) / S
    return np.exp(-np.einsum("ji,ji->j", a, a)), a


def firing_batch(Z: Array, C: Array, S: Array) -> Array:
    """Firing matrix (n×u) of n normalised samples Z (n×r); the regressor H of Eq. (34).

    Σ_i (z_i − c_ij)²/σ_ij² is expanded into two matrix products (no n×u×r temporary).
    """
    inv = 1.0 / (S * S)
    sq = (Z * Z) @ inv.T - 2.0 * Z @ (C * inv).T + np.sum(C * C * inv, axis=1)
    H: Array = np.exp(-np.maximum(sq, 0.0))
    return H


def output(W: Array, phi: Array) -> Array:
    """Network output y = W φ (m,)."""
    return W @ phi


def premise_gradients(phi: Array, a: Array, S: Array) -> Array:
    """Per-rule factor g_j (u×2r) of the rank-one Jacobian blocks G_j = w_j g_jᵀ."""
    scale = 2.0 * phi[:, None] * a / S
    return np.concatenate([scale, scale * a], axis=1)


def premise_jacobian(z: Array, C: Array, S: Array, W: Array) -> Array:
    """Full Jacobian ∂y/∂δ (m × u·2r) over all premise parameters, rule-major order."""
    phi, a = firing(z, C, S)
    g = premise_gradients(phi, a, S)
    return (W[:, :, None] * g[None, :, :]).reshape(W.shape[0], -1)
