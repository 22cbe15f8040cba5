"""Recording with rerun: drawing, offline conversion, the live recorder of a networked run, opening a recording.

:mod:`.draw` logs arrays, :mod:`.convert` is ``hetdat record``, :mod:`.live`
is ``python -m sim.record live`` and :mod:`.view` is ``hetdat view``.
"""

EXIT_BAD_INPUT = 2
"""The exit code of bad input, as for every ``hetdat`` command (:data:`sim.cli.EXIT_BAD_INPUT`)."""
