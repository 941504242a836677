"""Self-organising fuzzy neural network trained by a pair of parallel Kalman filters.

Imports only numpy and the standard library. See docs/fnn.md for the design.
"""

from wmmd.fnn.config import FnnConfig, FnnConfigError
from wmmd.fnn.model import Fnn, LearnResult
from wmmd.fnn.persist import FnnStateError

__all__ = ["Fnn", "FnnConfig", "FnnConfigError", "FnnStateError", "LearnResult"]
