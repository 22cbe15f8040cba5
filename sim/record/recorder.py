"""The recorder's former module, kept until sim/net names :mod:`sim.record.live` (its ``find_spec`` and imports).

Drawing is :mod:`sim.record.draw`, ``hetdat record`` :mod:`sim.record.convert`,
the live recorder :mod:`sim.record.live` and ``hetdat view`` :mod:`sim.record.view`.
"""

from sim.record.live import main, recorder_token_key

__all__ = ["main", "recorder_token_key"]
