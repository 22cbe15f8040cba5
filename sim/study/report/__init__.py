"""``hetdat report DIR [DIR ...]``: the report of any sweep, for the team in its folders.

It reads each folder's ``sweep.json`` and ``results.json`` (:mod:`sim.study.store`),
merges the folders of one scenario into one data set (:mod:`sim.study.dataset`; the
report names the folders it merged and those it could not, and why), and writes
``report.md``, ``report.json`` (the same findings for other tools) and figures, each
as PNG and PDF (:mod:`sim.study.figures`), into the first folder, or ``--out``
(:mod:`sim.study.report.write`). Every number in the text is computed by this package
from those results; a part whose grid keys the folders lack is skipped, and the
report says so. What it finds, a module each:

- the crossover of the two algorithms' tail tracking errors along every comm and
  sensing key swept, at every held combination, interpolated between grid points and
  bounded by the seeds' 95 % intervals (:mod:`sim.study.crossover`,
  :mod:`sim.study.report.crossings`);
- for every pair of comm keys, a 2-D map of the winner and the ratio
  (:mod:`sim.study.report.comm_maps`);
- the trade-off map of sensing quality against comm quality (when both are swept,
  :mod:`sim.study.report.tradeoff`);
- the drift of the mean when one link is lossier than its reverse, against the
  symmetric run (``network.links`` or ``network.links.N.loss.p`` swept,
  :mod:`sim.study.report.asymmetric`);
- lines of the errors against the comm delay and loss (:mod:`sim.study.report.draw`),
  and the cost in messages and bytes (:mod:`sim.study.report.cost`);
- which runs were checked for convergence in dt (:mod:`sim.study.report.convergence`),
  each finding marked by its own runs (:mod:`sim.study.report.marks`).
- for a realtime sweep (``hetdat sweep --networked``, ``run.mode = "realtime"``), each realtime cell
  beside its in-process twin (``OUT/twin``): the difference of each tail metric with its interval
  over the seeds, and what the processes measured, what degraded said first
  (:mod:`sim.study.report.realtime`).

Each point is the mean over a cell's seeds with a 95 % Student-t interval
(:func:`sim.results.intervals.mean_ci`); keys a figure does not plot are held at their first
grid value, which the caption names. A cell any of whose seeds diverged has no
tail error: it is drawn as a gap (lines) or marked (map) and counted in the text.
How numbers, values and keys are written is :mod:`sim.study.report.text`; the runs a
finding is drawn from, :mod:`sim.study.report.runs`.
"""
