"""``python -m sim.record``: the recorder's own entry point (the live recorder and offline conversion)."""

import sys

from sim.record.recorder import main

sys.exit(main())
