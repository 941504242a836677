"""An LWA4 module's board temperature (0x200D): a first-order model heated by the square of
the drive's torque, published as the module publishes it, every update period.

The model (an assumption of this project: SCHUNK publishes no thermal figures) is
``dT/dt = (AMBIENT + RISE_AT_PEAK · (τ / τ_peak)² − T) / TIME_CONSTANT``: sustained peak
torque heats the board to 85 °C within minutes, holding a joint still against nothing keeps
it at 25 °C. The value read by SDO (0x200D:1) is the model's at the last refresh, every
0x200D:2 ms (20 000 by default, as SCHUNK's device file gives it), as the module's own
update; the model itself runs on between refreshes.
"""

from __future__ import annotations

import math

AMBIENT = 25.0
"""°C: the board's temperature at rest (and at power-on)."""
RISE_AT_PEAK = 60.0
"""K above ambient that sustained peak torque reaches in the steady state."""
TIME_CONSTANT = 300.0
"""s: the board's thermal time constant (5 minutes)."""


class BoardTemperature:
    """The board of one module, whose peak torque is ``peak_torque`` (N·m); times are
    monotonic s. Not thread-safe: the drive's lock serialises its callers."""

    def __init__(self, peak_torque: float, now: float) -> None:
        self.peak_torque = peak_torque
        self.celsius = AMBIENT
        """°C: the model's temperature now."""
        self.published = AMBIENT
        """°C: 0x200D:1, the value at the last refresh."""
        self._advanced = now
        self._refreshed = now

    def advance(self, now: float, torque: float, update_period: float) -> None:
        """Run the model from its last call to ``now`` at ``torque`` (N·m, held since), and
        refresh the published value when ``update_period`` (s) has passed since the last."""
        dt = max(0.0, now - self._advanced)
        self._advanced = now
        load = torque / self.peak_torque if self.peak_torque > 0 else 0.0
        target = AMBIENT + RISE_AT_PEAK * load * load
        self.celsius = target + (self.celsius - target) * math.exp(-dt / TIME_CONSTANT)
        if now - self._refreshed >= update_period:
            self._refreshed = now
            self.published = self.celsius

    def heat(self, celsius: float) -> None:
        """The board at ``celsius`` now (an injection: a hot environment, a blocked fan);
        published at the next refresh, then relaxing with the time constant."""
        self.celsius = celsius

    def reboot(self, now: float) -> None:
        """A reboot: the board keeps its heat; the published value is refreshed at once."""
        self._refreshed = now
        self.published = self.celsius
