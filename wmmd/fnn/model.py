"""The self-organising FNN trained online by a pair of Kalman filters: the public object.

One :meth:`Fnn.learn` call per control cycle does, for a sample (x, target):

1. reject non-finite input or target (counted, no state change);
2. a priori output y = Wφ(x) and error e = target − y;
3. growth (Eq. 55): if ‖e‖ > k_e and d_min > k_d, compute GF over the sliding window plus
   this sample; if GF < k_gf add a rule c = z, σ = k_0·d_min, w = e (at the cap: stop, or
   replace the rule of smallest contribution). A rule added at z makes the output at z equal
   the target, so no filter step is taken on that sample;
4. otherwise the weight KF, then the premise EKF on the residual left after the weight
   update (sequential use of the pair, so one error is not corrected twice);
5. the proposed state is committed only if every number in it is finite.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from wmmd.fnn import persist
from wmmd.fnn.config import FnnConfig
from wmmd.fnn.ekf import (
    decoupled_premise_gain,
    downdate_blocks,
    firing_scale,
    global_premise_step,
    weight_step,
)
from wmmd.fnn.growth import (
    SampleWindow,
    distance_criterion,
    error_criterion,
    generalisation_factor,
    smallest_contribution,
)
from wmmd.fnn.network import Array, firing, normalise, premise_gradients

logger = logging.getLogger(__name__)

_V_MAX = 1e100
"""Bound on a downdate vector entry: with |P_ab| ≤ p_max the downdate stays finite."""

_COUNTERS = ("samples", "rules_added", "rules_replaced", "rejected", "nonfinite_inputs",
             "nonfinite_outputs")


@dataclass(frozen=True)
class LearnResult:
    """Outcome of one learning step. ``error_norm`` is the a priori ‖e‖ (output units)."""

    added: bool = False
    replaced: bool = False
    rejected: bool = False
    error_norm: float = 0.0


class Fnn:
    """Self-organising FNN with r inputs and m outputs (see the module docstring).

    ``input_low``/``input_high`` are the configured ranges of the raw inputs (caller's units);
    they map to [-1, 1]. ``model_digest`` identifies the robot model the state is learned on.

    Why one class of about 300 lines: growth, the two filters and the saved state all change
    the same arrays (C, S, W, both covariances, the window) and must commit them together or
    not at all; the mathematics lives in pure functions (:mod:`~wmmd.fnn.network`,
    :mod:`~wmmd.fnn.growth`, :mod:`~wmmd.fnn.ekf`), this class sequences them. The growth
    test is :meth:`_grow` alone; checking a saved state is :func:`_check_state`.
    """

    def __init__(
        self,
        config: FnnConfig,
        n_inputs: int,
        n_outputs: int,
        input_low: Array | list[float],
        input_high: Array | list[float],
        input_names: list[str],
        output_names: list[str],
        model_digest: str,
    ) -> None:
        self.config = config
        self.n_inputs = n_inputs
        self.n_outputs = n_outputs
        self.input_low = np.array(input_low, dtype=float)
        self.input_high = np.array(input_high, dtype=float)
        self.input_names = list(input_names)
        self.output_names = list(output_names)
        self.model_digest = model_digest
        self._check_identity()
        r, m = n_inputs, n_outputs
        self.C = np.zeros((0, r))
        self.S = np.zeros((0, r))
        self.W = np.zeros((m, 0))
        self.P_weight = np.zeros((0, 0))
        self.P_premise = np.zeros((0, 2 * r, 2 * r) if self._decoupled else (0, 0))
        self.window = SampleWindow.empty(config.gf_window, r, m)
        self._work = np.empty(0)
        """Scratch of the decoupled premise covariance's shape for its downdate."""
        self.counters = dict.fromkeys(_COUNTERS, 0)
        self.last_gf = -1.0
        self._last_gf_sample = -(1 << 62)

    @property
    def rules(self) -> int:
        """Current rule count u."""
        return int(self.C.shape[0])

    @property
    def _decoupled(self) -> bool:
        return self.config.premise_mode == "decoupled"

    def _check_identity(self) -> None:
        r, m = self.n_inputs, self.n_outputs
        if r < 1 or m < 1:
            raise ValueError(f"n_inputs ({r}) and n_outputs ({m}) must be ≥ 1")
        if self.input_low.shape != (r,) or self.input_high.shape != (r,):
            raise ValueError(f"input_low/input_high must have shape ({r},)")
        if not np.all(np.isfinite(self.input_low) & np.isfinite(self.input_high)):
            raise ValueError("input_low/input_high must be finite")
        if not np.all(self.input_high > self.input_low):
            raise ValueError("input_high must exceed input_low in every dimension")
        if len(self.input_names) != r or len(self.output_names) != m:
            raise ValueError(f"need {r} input names and {m} output names")

    def normalised(self, x: Array) -> Array:
        """x mapped to normalised input units ([-1, 1] over the configured range)."""
        return normalise(x, self.input_low, self.input_high, self.config.input_clip)

    def _as_vector(self, v: Array | list[float], n: int, what: str) -> Array:
        a = np.asarray(v, dtype=float)
        if a.shape != (n,):
            raise ValueError(f"{what} must have shape ({n},), got {a.shape}")
        return a

    def predict(self, x: Array | list[float]) -> Array:
        """Output y (m,) for raw input x (r,); zeros for a non-finite x (counted)."""
        x = self._as_vector(x, self.n_inputs, "x")
        if not np.isfinite(x).all():
            self.counters["nonfinite_inputs"] += 1
            return np.zeros(self.n_outputs)
        phi, _ = firing(self.normalised(x), self.C, self.S)
        y = self.W @ phi
        if not np.isfinite(y).all():
            self.counters["nonfinite_outputs"] += 1
            return np.zeros(self.n_outputs)
        return y

    def learn(self, x: Array | list[float], target: Array | list[float]) -> LearnResult:
        """One structure + parameter learning step on the sample (x, target)."""
        x = self._as_vector(x, self.n_inputs, "x")
        target = self._as_vector(target, self.n_outputs, "target")
        if not (np.isfinite(x).all() and np.isfinite(target).all()):
            return self._reject(0.0)
        z = self.normalised(x)
        if self.rules == 0:
            self._append_rule(z, np.full(self.n_inputs, self.config.sigma_0), target)
            return self._commit(z, target, LearnResult(added=True))
        phi, a = firing(z, self.C, self.S)
        with np.errstate(over="ignore", invalid="ignore"):
            e = target - self.W @ phi
            e_norm = float(np.sqrt(np.sum(e * e)))
        if not np.isfinite(e_norm):
            return self._reject(0.0)
        grown = self._grow(z, phi, e, e_norm, target)
        if grown is not None:
            return self._commit(z, target, grown)
        if not self._filter_step(phi, a, e, target):
            return self._reject(e_norm)
        return self._commit(z, target, LearnResult(error_norm=e_norm))

    def add_rule(self, x: Array | list[float]) -> None:
        """Add a rule centred at raw input x (r,) with zero weights, its width as growth
        gives one: max(k_overlap·d_min, σ_floor), d_min the distance to the nearest centre
        (σ_0 for the first rule). A given rule count without training (``wmmd bench loop
        --rules``). ValueError for a non-finite x or at the cap."""
        x = self._as_vector(x, self.n_inputs, "x")
        if not np.isfinite(x).all():
            raise ValueError("x must be finite")
        cfg = self.config
        if self.rules >= cfg.max_rules:
            raise ValueError(f"the network holds max_rules = {cfg.max_rules} rules already")
        z = self.normalised(x)
        width = (np.full(self.n_inputs, cfg.sigma_0) if self.rules == 0
                 else self._width(self._nearest(z)))
        self._append_rule(z, width, np.zeros(self.n_outputs))

    def _nearest(self, z: Array) -> float:
        """d_min: the distance (normalised units) from z to the nearest centre."""
        return float(np.sqrt(np.min(np.einsum("ji,ji->j", z - self.C, z - self.C))))

    def _width(self, d_min: float) -> Array:
        """A new rule's widths: max(k_0·d_min, σ_floor) in every input."""
        cfg = self.config
        return np.full(self.n_inputs, max(cfg.k_overlap * d_min, cfg.sigma_floor))

    def _reject(self, e_norm: float) -> LearnResult:
        self.counters["rejected"] += 1
        logger.debug("learning step rejected (non-finite numbers)")
        return LearnResult(rejected=True, error_norm=e_norm)

    def _commit(self, z: Array, target: Array, result: LearnResult) -> LearnResult:
        self.window.push(z, target)
        self.counters["samples"] += 1
        return result

    def _grow(
        self, z: Array, phi: Array, e: Array, e_norm: float, target: Array
    ) -> LearnResult | None:
        """Apply the growth criteria; returns the result if a rule was added or replaced."""
        cfg, i = self.config, self.counters["samples"]
        at_cap = self.rules >= cfg.max_rules
        if (at_cap and cfg.cap_policy == "stop") or not error_criterion(e_norm, i, cfg):
            return None
        d_min = self._nearest(z)
        if not distance_criterion(d_min, i, cfg):
            return None
        if i - self._last_gf_sample < cfg.gf_interval:
            return None
        self._last_gf_sample = i
        H = np.vstack([self.window.firing(self.C, self.S), phi])
        D = np.vstack([self.window.targets(), target])
        self.last_gf = generalisation_factor(H, D, cfg.gf_firing_eps, cfg.gf_mean_removed)
        if self.last_gf >= cfg.k_gf:
            return None
        width = self._width(d_min)
        if at_cap:
            self._replace_rule(smallest_contribution(H, self.W), z, width, e)
            return LearnResult(replaced=True, error_norm=e_norm)
        self._append_rule(z, width, e)
        return LearnResult(added=True, error_norm=e_norm)

    def _premise_block(self) -> Array:
        r, cfg = self.n_inputs, self.config
        return np.diag(np.r_[np.full(r, cfg.p0_centre), np.full(r, cfg.p0_width)])

    def _append_rule(self, centre: Array, width: Array, weight: Array) -> None:
        u, cfg = self.rules, self.config
        self.C = np.vstack([self.C, centre])
        self.S = np.vstack([self.S, width])
        self.W = np.column_stack([self.W, np.clip(weight, -cfg.weight_bound, cfg.weight_bound)])
        Pw = np.zeros((u + 1, u + 1))
        Pw[:u, :u] = self.P_weight
        Pw[u, u] = cfg.p0_weight
        self.P_weight = Pw
        block = self._premise_block()
        if self._decoupled:
            self.P_premise = np.concatenate([self.P_premise, block[None]], axis=0)
        else:
            n = self.P_premise.shape[0]
            Pp = np.zeros((n + block.shape[0],) * 2)
            Pp[:n, :n] = self.P_premise
            Pp[n:, n:] = block
            self.P_premise = Pp
        self.counters["rules_added"] += 1
        logger.debug("rule %d added", u)

    def _replace_rule(self, j: int, centre: Array, width: Array, weight: Array) -> None:
        cfg = self.config
        self.C[j], self.S[j] = centre, width
        self.W[:, j] = np.clip(weight, -cfg.weight_bound, cfg.weight_bound)
        self.P_weight[j, :] = 0.0
        self.P_weight[:, j] = 0.0
        self.P_weight[j, j] = cfg.p0_weight
        if self._decoupled:
            self.P_premise[j] = self._premise_block()
        else:
            sl = slice(2 * self.n_inputs * j, 2 * self.n_inputs * (j + 1))
            self.P_premise[sl, :] = 0.0
            self.P_premise[:, sl] = 0.0
            self.P_premise[sl, sl] = self._premise_block()
        self.counters["rules_replaced"] += 1
        logger.debug("rule %d replaced", j)

    def _filter_step(self, phi: Array, a: Array, e: Array, target: Array) -> bool:
        """Weight KF then premise EKF; commits and returns True only if all is finite.

        Every proposed quantity is checked before anything is written; the decoupled
        covariance downdate is then applied in place (no 2r×2r×u temporaries to allocate).
        """
        cfg, r = self.config, self.n_inputs
        if cfg.parameter_learning == "gradient":
            return self._gradient_step(phi, a, e)
        scale = firing_scale(phi) if cfg.q_firing_scaled else 1.0
        W, Pw = weight_step(self.W, self.P_weight, phi, e, cfg.r_weight,
                            cfg.q_weight * scale, cfg.p_max_weight)
        W = np.clip(W, -cfg.weight_bound, cfg.weight_bound)
        e1 = target - W @ phi
        g = premise_gradients(phi, a, self.S)
        Pp = self.P_premise
        if cfg.parameter_learning == "weights_kf":
            if not np.isfinite(np.array([W.sum(), Pw.sum()])).all():
                return False
            self.W, self.P_weight = W, Pw
            return True
        if self._decoupled:
            step, v = decoupled_premise_gain(Pp, g, W, e1, cfg.r_premise)
            delta = np.hstack([self.C, self.S]) + step
            checks = [float(np.max(np.abs(v), initial=0.0)) < _V_MAX]
        else:
            G = (W[:, :, None] * g[None, :, :]).reshape(self.n_outputs, -1)
            q = np.repeat(np.broadcast_to(cfg.q_premise * scale, phi.shape), 2 * r)
            flat, Pp = global_premise_step(np.hstack([self.C, self.S]).ravel(), Pp, G, e1,
                                           cfg.r_premise, q, cfg.p_max_premise)
            delta = flat.reshape(self.rules, 2 * r)
            checks = [bool(np.isfinite(Pp.sum()))]
        sums = np.array([W.sum(), Pw.sum(), delta.sum()])
        if not (all(checks) and np.isfinite(sums).all()):
            return False
        self.W, self.P_weight = W, Pw
        self.C = np.clip(delta[:, :r], -cfg.centre_bound, cfg.centre_bound)
        self.S = np.maximum(delta[:, r:], cfg.sigma_floor)
        if self._decoupled:
            if self._work.shape != self.P_premise.shape:
                self._work = np.empty_like(self.P_premise)
            downdate_blocks(self.P_premise, v, cfg.q_premise * scale, cfg.p_max_premise,
                            self._work)
        else:
            self.P_premise = Pp
        return True

    def _gradient_step(self, phi: Array, a: Array, e: Array) -> bool:
        """Baseline: one step of gradient descent on ½‖e‖² over weights and premises."""
        cfg, r = self.config, self.n_inputs
        g = premise_gradients(phi, a, self.S) * (self.W.T @ e)[:, None]
        W = np.clip(self.W + cfg.gd_rate_weight * np.outer(e, phi), -cfg.weight_bound,
                    cfg.weight_bound)
        delta = np.hstack([self.C, self.S]) + cfg.gd_rate_premise * g
        if not np.isfinite(np.array([W.sum(), delta.sum()])).all():
            return False
        self.W = W
        self.C = np.clip(delta[:, :r], -cfg.centre_bound, cfg.centre_bound)
        self.S = np.maximum(delta[:, r:], cfg.sigma_floor)
        return True

    def stats(self) -> dict[str, float | int]:
        """Telemetry: rule count, counters, last GF (−1 before the first) and P traces."""
        out: dict[str, float | int] = {"rules": self.rules, **self.counters}
        out["last_gf"] = float(self.last_gf)
        out["trace_p_weight"] = float(np.trace(self.P_weight))
        out["trace_p_premise"] = float(np.sum(np.diagonal(self.P_premise, axis1=-2, axis2=-1)))
        return out

    def identity(self) -> dict[str, object]:
        """What a saved state must match to be loaded into this network."""
        return {
            "input_names": self.input_names,
            "output_names": self.output_names,
            "model_digest": self.model_digest,
            "input_low": self.input_low.tolist(),
            "input_high": self.input_high.tolist(),
            "premise_mode": self.config.premise_mode,
            "gf_window": self.config.gf_window,
        }

    def export_state(self) -> tuple[dict[str, Any], dict[str, Array]]:
        """The complete learned state: a header and a copy of every array (µs to a few ms,
        O(rules × inputs²)), for a saver thread; what :meth:`save` writes."""
        header = {
            "identity": self.identity(),
            "counters": dict(self.counters),
            "last_gf": float(self.last_gf),
            "window_next": self.window.next,
            "window_count": self.window.count,
        }
        return header, {k: np.array(v, copy=True) for k, v in self._arrays().items()}

    def import_state(self, header: Mapping[str, Any], arrays: Mapping[str, Array]) -> None:
        """Replace the whole state by one :meth:`export_state` gave. Raises
        :class:`persist.FnnStateError` (state unchanged) unless it fits this network."""
        header, arrays = dict(header), dict(arrays)
        _check_state(self, header, arrays)
        self.C, self.S, self.W = arrays["centres"], arrays["widths"], arrays["weights"]
        self.P_weight, self.P_premise = arrays["p_weight"], arrays["p_premise"]
        self.window = SampleWindow(arrays["window_z"], arrays["window_t"],
                                   int(header["window_next"]), int(header["window_count"]))
        self.counters = {k: int(header["counters"][k]) for k in _COUNTERS}
        self.last_gf = float(header["last_gf"])

    def save(self, path: str | Path) -> None:
        """Write the complete learned state to ``path`` atomically."""
        persist.write(Path(path), *self.export_state())

    def _arrays(self) -> dict[str, Array]:
        return {
            "centres": self.C, "widths": self.S, "weights": self.W,
            "p_weight": self.P_weight, "p_premise": self.P_premise,
            "window_z": self.window.z, "window_t": self.window.t,
        }

    def load(self, path: str | Path) -> None:
        """Replace the whole state by the one saved in ``path``.

        Raises :class:`persist.FnnStateError` (state unchanged) for a missing, corrupt,
        truncated or foreign file, another format version or a mismatching identity/shape.
        """
        self.import_state(*persist.read(Path(path)))
        logger.info("FNN state loaded from %s: %d rules", path, self.rules)


def _check_state(net: Fnn, header: dict[str, Any], arrays: dict[str, Array]) -> None:
    """Raise FnnStateError unless a saved state fits the network ``net`` exactly: its
    identity, array names and shapes, finite numbers, positive widths, counters, window."""
    mine, theirs = net.identity(), header.get("identity")
    if not isinstance(theirs, dict):
        raise persist.FnnStateError("state file has no identity header")
    for key, value in mine.items():
        if theirs.get(key) != value:
            raise persist.FnnStateError(
                f"state file {key} is {theirs.get(key)!r}, this network has {value!r}"
            )
    if set(arrays) != set(net._arrays()):
        raise persist.FnnStateError(
            f"state file holds arrays {sorted(arrays)}, expected {sorted(net._arrays())}"
        )
    match arrays["centres"].shape:
        case (rules, _inputs):
            u = rules
        case _:
            u = -1  # not a matrix: refused as a rule count below
    r, m, n = net.n_inputs, net.n_outputs, net.config.gf_window
    if not 0 <= u <= net.config.max_rules:
        raise persist.FnnStateError(
            f"state file holds {u} rules, the configured cap is {net.config.max_rules}"
        )
    premise = (u, 2 * r, 2 * r) if net._decoupled else (2 * r * u, 2 * r * u)
    expected = {"centres": (u, r), "widths": (u, r), "weights": (m, u), "p_weight": (u, u),
                "p_premise": premise, "window_z": (n, r), "window_t": (n, m)}
    for name, shape in expected.items():
        if arrays[name].shape != shape:
            raise persist.FnnStateError(
                f"state file array {name} has shape {arrays[name].shape}, expected {shape}"
            )
        if not np.all(np.isfinite(arrays[name])):
            raise persist.FnnStateError(f"state file array {name} holds non-finite values")
    if not np.all(arrays["widths"] > 0.0):
        raise persist.FnnStateError("state file holds non-positive widths")
    counters = header.get("counters")
    if not (isinstance(counters, dict) and all(
            isinstance(counters.get(k), int) for k in _COUNTERS)):
        raise persist.FnnStateError("state file counters are missing or malformed")
    count, nxt = header.get("window_count"), header.get("window_next")
    if not (isinstance(count, int) and isinstance(nxt, int) and 0 <= count <= n
            and 0 <= nxt < n and isinstance(header.get("last_gf"), float)):
        raise persist.FnnStateError("state file window/GF fields are malformed")
