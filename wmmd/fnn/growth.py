"""Structure learning (Sect. 3.1, 3.3): the three growth criteria and the GF by QR.

The error and distance criteria are O(u·r) and are evaluated every sample; the generalisation
factor needs a QR of the firing matrix over a sliding window and is evaluated only when the
other two already hold (Eq. 55 is a conjunction).
"""

from __future__ import annotations

import logging

import numpy as np

from wmmd.fnn.config import FnnConfig
from wmmd.fnn.network import Array, firing_batch

logger = logging.getLogger(__name__)

_RANK_TOL = 1e-9
"""|R_kk| below this fraction of the largest column norm marks a dependent QR column."""


def error_threshold(i: int, cfg: FnnConfig) -> float:
    """k_e = max(e_max·β^i, e_min) of Eq. (29) for sample index i, output units."""
    return max(cfg.e_max * cfg.beta ** i, cfg.e_min)


def distance_threshold(i: int, cfg: FnnConfig) -> float:
    """k_d = max(d_max·γ^i, d_floor) of Eq. (32) for sample index i, normalised units."""
    return max(cfg.d_max * cfg.gamma ** i, cfg.d_floor)


def error_criterion(e_norm: float, i: int, cfg: FnnConfig) -> bool:
    """True when the system error ‖e‖ exceeds k_e (Eq. 29)."""
    return e_norm > error_threshold(i, cfg)


def distance_criterion(d_min: float, i: int, cfg: FnnConfig) -> bool:
    """True when the nearest centre lies beyond the accommodation boundary k_d (Eq. 32)."""
    return d_min > distance_threshold(i, cfg)


def generalisation_factor(H: Array, D: Array, firing_eps: float,
                          mean_removed: bool = False) -> float:
    """GF = Σ_k err_k of Eq. (41-43) for firing matrix H (n×u) and targets D (n×m).

    For several outputs err_k = ‖p_kᵀD‖² / (p_kᵀp_k·‖D‖²_F), the sum over outputs of the
    single-output ratios weighted by each output's energy. Columns whose peak firing is
    below ``firing_eps`` carry no information over the window and are dropped, as are
    columns that the QR finds numerically dependent. ``mean_removed``: each column of D
    has its mean subtracted first (Eq. 40's variance; H is not centred). GF ∈ [0, 1].
    """
    if mean_removed:
        D = D - D.mean(axis=0)
    energy = float(np.sum(D * D))
    if energy <= 0.0:
        return 1.0
    Hk = H[:, H.max(axis=0) >= firing_eps] if H.size else H
    if Hk.shape[1] == 0:
        return 0.0
    Q, R = np.linalg.qr(Hk)
    diag = np.abs(np.diag(R))
    keep = diag > _RANK_TOL * max(float(np.max(np.linalg.norm(Hk, axis=0))), 1e-300)
    proj = Q[:, keep].T @ D
    return float(min(np.sum(proj * proj) / energy, 1.0))


def smallest_contribution(H: Array, W: Array) -> int:
    """Index of the rule with the smallest contribution ‖w_j‖·mean_n φ_j over the window."""
    return int(np.argmin(np.linalg.norm(W, axis=0) * H.mean(axis=0)))


class SampleWindow:
    """Ring buffer of the most recent normalised inputs ``z`` (n×r) and targets ``t`` (n×m).

    ``next`` is the slot written next, ``count`` the number of valid rows.
    """

    def __init__(self, z: Array, t: Array, next_slot: int = 0, count: int = 0) -> None:
        self.z = z
        self.t = t
        self.next = next_slot
        self.count = count

    @classmethod
    def empty(cls, length: int, n_inputs: int, n_outputs: int) -> SampleWindow:
        """A window of ``length`` samples holding nothing yet."""
        return cls(np.zeros((length, n_inputs)), np.zeros((length, n_outputs)))

    def push(self, z: Array, target: Array) -> None:
        """Append one sample, overwriting the oldest when full."""
        self.z[self.next] = z
        self.t[self.next] = target
        self.next = (self.next + 1) % self.z.shape[0]
        self.count = min(self.count + 1, self.z.shape[0])

    def targets(self) -> Array:
        """The stored targets (count×m) in storage order (order does not matter for GF)."""
        return self.t[: self.count]

    def firing(self, C: Array, S: Array) -> Array:
        """Firing matrix (count×u) of the stored inputs."""
        return firing_batch(self.z[: self.count], C, S)
