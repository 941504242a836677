"""Self-organising fuzzy neural network trained by a pair of parallel Kalman filters.

Imports only numpy and the standard library. See docs/fnn.md for the design. The network
(``Fnn``) and its state file are imported on first use, so that a configuration loading
``FnnConfig`` does not load them.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from wmmd.fnn.config import FnnConfig, FnnConfigError

if TYPE_CHECKING:
    from wmmd.fnn.model import Fnn, LearnResult
    from wmmd.fnn.persist import FnnStateError

_LAZY = {"Fnn": "wmmd.fnn.model", "LearnResult": "wmmd.fnn.model",
         "FnnStateError": "wmmd.fnn.persist"}
"""Names imported on first use, by the module defining them."""

__all__ = ["Fnn", "FnnConfig", "FnnConfigError", "FnnStateError", "LearnResult"]


def __getattr__(name: str) -> Any:
    """The lazily imported names of ``_LAZY`` (PEP 562)."""
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
