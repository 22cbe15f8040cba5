"""``python -m sim.record``: the recorder's own entry point (the live recorder, :mod:`sim.record.live`)."""

import sys

from sim.record.live import main

sys.exit(main())
