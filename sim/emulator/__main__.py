"""``python -m sim.emulator``: the same as ``wmmd emulate``."""

import sys

from sim.emulator.cli import main

sys.exit(main())
