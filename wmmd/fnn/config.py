"""Configuration of the self-organising FNN: every threshold, with its default and unit.

Inputs are normalised to [-1, 1] over their configured ranges before anything else, so all
distances and widths below are in *normalised input units*. Errors, weights and noise
variances are in the caller's output units (for torques: N·m and (N·m)²).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, cast

logger = logging.getLogger(__name__)

CAP_POLICIES = ("stop", "replace")
MAX_RULES_LIMIT = 4096
"""The largest rule cap (max_rules) a configuration may set."""
MAX_GF_CYCLES = 65536
"""The largest growth-test window and interval (gf_window, gf_interval), in cycles."""
MIN_GF_WINDOW = 2
"""The smallest growth-test window (gf_window), in cycles: a window spans two samples."""
PARAMETER_LEARNING = ("ekf", "weights_kf", "gradient")
PREMISE_MODES = ("decoupled", "global")


class FnnConfigError(ValueError):
    """A configuration value is unknown, of the wrong type or out of range."""


@dataclass(frozen=True)
class FnnConfig:
    """Thresholds and filter tunings of the FNN (Sect. 3 of the paper).

    Growth (Eq. 29-32, 43, 55): a rule is added for sample i only when
    ``‖e‖ > max(e_max·β^i, e_min)``, ``d_min > max(d_max·γ^i, d_floor)`` and ``GF < k_gf``.
    """

    max_rules: int = 64
    """Hard cap on the rule count (a daemon runs for days)."""
    cap_policy: str = "stop"
    """At the cap: ``stop`` growing, or ``replace`` the rule of smallest contribution
    (‖w_j‖ times its mean firing over the GF window)."""
    e_max: float = 1.0
    """Initial error threshold of Eq. (29), output units."""
    e_min: float = 0.05
    """Floor of the error threshold (desired accuracy), output units."""
    beta: float = 0.99
    """Per-sample decay of the error threshold, 0 < β < 1."""
    d_max: float = 1.0
    """Initial accommodation boundary of Eq. (32), normalised input units."""
    d_floor: float = 0.1
    """Floor of the accommodation boundary, normalised input units."""
    gamma: float = 0.99
    """Per-sample decay of the accommodation boundary, 0 < γ < 1."""
    k_gf: float = 0.995
    """Generalisation-factor threshold: grow only when GF < k_gf (0 < k_gf ≤ 1)."""
    gf_window: int = 256
    """Samples in the sliding window of the GF QR (5.1 s at 50 Hz); must exceed ``max_rules``.
    Long enough for a well-posed least squares at the cap (4 × 64 rows) and to span a motion
    segment: over a window much shorter than the motion, a few smooth firing columns fit any
    arc of targets, GF → 1 and growth stalls."""
    gf_interval: int = 1
    """Samples between two GF evaluations: when the error and distance criteria hold, the
    QR (the costly part: 0.1–0.7 ms at 64–128 rules) runs at most once every
    ``gf_interval`` samples; the samples in between do not grow. 1: every sample (the
    paper). The daemon uses 10 (0.2 s at 50 Hz), where the two cheap criteria hold on most
    cycles of a trajectory the network has not yet covered."""
    gf_firing_eps: float = 1e-4
    """QR columns (rules) whose peak firing over the window is below this are dropped."""
    gf_mean_removed: bool = True
    """GF on the targets with their mean removed: each output's mean over the window is
    subtracted from its column of D before the energy ratio (a reading of Eq. 40's "on
    eliminating the mean"; off: Eq. 41-42 on the raw targets, where a constant offset such
    as gravity keeps GF near 1 and growth stalls)."""
    k_overlap: float = 1.2
    """Overlap factor k_0 > 1: new width = k_0·d_min."""
    sigma_0: float = 0.5
    """Width of the first rule, normalised input units."""
    sigma_floor: float = 0.02
    """Lower bound on every width, normalised input units."""
    parameter_learning: str = "ekf"
    """``ekf``: the EKF pair (Sect. 3.2); ``weights_kf``: the weight KF alone, premises fixed
    at growth; ``gradient``: plain gradient descent on ½‖e‖² (the baseline of --compare)."""
    gd_rate_weight: float = 0.05
    """Gradient-descent learning rate of the weights (``parameter_learning="gradient"``)."""
    gd_rate_premise: float = 1e-4
    """Gradient-descent learning rate of centres and widths."""
    premise_mode: str = "decoupled"
    """Premise EKF: ``decoupled`` (one block per rule, O(u·r²)) or ``global`` (O((u·r)²))."""
    r_premise: float = 1.0
    """Measurement-noise variance R of the premise EKF, output units²."""
    r_weight: float = 1.0
    """Measurement-noise variance R of the weight KF, output units²."""
    q_premise: float = 1e-6
    """Process-noise variance Q per premise parameter per sample."""
    q_weight: float = 1e-3
    """Process-noise variance Q per weight per sample, output units²."""
    q_firing_scaled: bool = False
    """Scale both filters' Q per rule by its firing normalised to the most excited rule's
    (φ_j / max_k φ_k): that rule gets the full Q, a rule that does not fire none, so the
    covariances of rules rarely visited stay bounded instead of growing by Q every sample
    to ``p_max_*`` (a weight variance reaches 1e4 in ≈ 55 h at 50 Hz)."""
    p0_centre: float = 1e-3
    """Initial variance of a new rule's centres, normalised units²."""
    p0_width: float = 1e-3
    """Initial variance of a new rule's widths, normalised units²."""
    p0_weight: float = 10.0
    """Initial variance of a new rule's weights, output units²."""
    p_max_premise: float = 1.0
    """Upper bound on a premise variance (diagonal of P), normalised units²."""
    p_max_weight: float = 1e4
    """Upper bound on a weight variance (diagonal of P), output units²."""
    weight_bound: float = 1e6
    """|w| is clipped to this, output units, so the output is always finite."""
    centre_bound: float = 3.0
    """|c| is clipped to this, normalised units (the input box is [-1, 1])."""
    input_clip: float = 10.0
    """Normalised inputs are clipped to ±input_clip before use."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            _check_range(f.name, getattr(self, f.name), f.name)
        if self.gf_window <= self.max_rules:
            raise FnnConfigError(
                f"gf_window: {self.gf_window} must exceed max_rules ({self.max_rules}) so the "
                "QR of the firing matrix has more rows than columns"
            )
        if self.e_min > self.e_max:
            raise FnnConfigError(f"e_min: {self.e_min} must not exceed e_max ({self.e_max})")
        if self.d_floor > self.d_max:
            raise FnnConfigError(f"d_floor: {self.d_floor} must not exceed d_max ({self.d_max})")

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any], path: str = "fnn") -> FnnConfig:
        """Build a config from a mapping (e.g. parsed YAML); missing keys take defaults.

        Raises FnnConfigError naming ``path.key``, the value and what was expected.
        """
        if not isinstance(d, Mapping):
            raise FnnConfigError(f"{path}: expected a mapping, got {type(d).__name__} {d!r}")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in d.items():
            if key not in fields:
                raise FnnConfigError(
                    f"{path}.{key}: unknown key (known: {', '.join(sorted(fields))})"
                )
            kwargs[key] = _coerce(f"{path}.{key}", value, type(fields[key].default))
            _check_range(key, kwargs[key], f"{path}.{key}")
        try:
            return cls(**kwargs)
        except FnnConfigError as exc:
            raise FnnConfigError(f"{path}.{exc}") from None


def _coerce(where: str, value: Any, kind: type) -> Any:
    """Check ``value`` is of ``kind`` (an int is accepted for a float; a bool only for a
    bool)."""
    accepted: tuple[type, ...] = (float, int) if kind is float else (kind,)
    if isinstance(value, bool) is not (kind is bool) or not isinstance(value, accepted):
        raise FnnConfigError(
            f"{where}: expected {kind.__name__}, got {type(value).__name__} {value!r}"
        )
    return float(cast(float, value)) if kind is float else value


_OPEN_UNIT = ("beta", "gamma")
_POSITIVE = (
    "e_max", "d_max", "k_gf", "gf_firing_eps", "sigma_0", "sigma_floor", "r_premise", "r_weight",
    "p0_centre", "p0_width", "p0_weight", "p_max_premise", "p_max_weight", "weight_bound",
    "centre_bound", "input_clip",
)
_NON_NEGATIVE = ("e_min", "d_floor", "q_premise", "q_weight", "gd_rate_weight",
                 "gd_rate_premise")


def _check_range(name: str, value: Any, where: str) -> None:
    """Raise FnnConfigError when field ``name`` holds an out-of-range ``value``."""
    expected = None
    if isinstance(value, float) and not math.isfinite(value):
        expected = "a finite number"
    elif name in _OPEN_UNIT and not 0.0 < value < 1.0:
        expected = "a number in (0, 1)"
    elif name == "k_gf" and not 0.0 < value <= 1.0:
        expected = "a number in (0, 1]"
    elif name in _POSITIVE and not value > 0.0:
        expected = "a number > 0"
    elif name in _NON_NEGATIVE and not value >= 0.0:
        expected = "a number ≥ 0"
    elif name == "k_overlap" and not value > 1.0:
        expected = "a number > 1"
    elif name == "max_rules" and not 1 <= value <= MAX_RULES_LIMIT:
        expected = f"an integer in [1, {MAX_RULES_LIMIT}]"
    elif name == "gf_window" and not MIN_GF_WINDOW <= value <= MAX_GF_CYCLES:
        expected = f"an integer in [{MIN_GF_WINDOW}, {MAX_GF_CYCLES}]"
    elif name == "gf_interval" and not 1 <= value <= MAX_GF_CYCLES:
        expected = f"an integer in [1, {MAX_GF_CYCLES}]"
    elif name == "cap_policy" and value not in CAP_POLICIES:
        expected = f"one of {CAP_POLICIES}"
    elif name == "parameter_learning" and value not in PARAMETER_LEARNING:
        expected = f"one of {PARAMETER_LEARNING}"
    elif name == "premise_mode" and value not in PREMISE_MODES:
        expected = f"one of {PREMISE_MODES}"
    if expected is not None:
        raise FnnConfigError(f"{where}: {value!r} is out of range, expected {expected}")
