"""``hetdat bench engine|net|sweep|load|starts``: run one benchmark, print a table or JSON.

Benchmarks report medians of several runs measured in the same invocation, and
the targets they are held to; tests never time anything. One module per
benchmark: :mod:`sim.bench.engine` (the in-process engine), :mod:`sim.bench.net`
(the Zenoh runtime), :mod:`sim.bench.sweep` (an in-process sweep),
:mod:`sim.bench.load` (the realtime runtime under load) and
:mod:`sim.bench.starts` (does every networked start come up?). Each is imported
only when asked for.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from sim.bench.common import stderr_log


def run_benchmark(args: argparse.Namespace) -> dict[str, Any]:
    """The result of the benchmark ``args.what`` (not ``starts``, which reports itself) for the command's arguments."""
    if args.what == "engine":
        from sim.bench.engine import bench_engine

        return bench_engine(args.repeats, args.quick, None if args.json else stderr_log(False))
    if args.what == "sweep":
        from sim.bench.sweep import bench_sweep_command

        return bench_sweep_command(args)
    if args.what == "load":
        from sim.bench.load import bench_load

        return bench_load(args)
    from sim.bench.net import bench_net

    return bench_net(args)


def print_table(res: dict[str, Any]) -> None:
    """A benchmark's figures, one per line, then each target's verdict."""
    for key, val in res.items():
        if key.endswith(("_runs", "_probes")) or key in ("targets", "machine", "links_with_loss", "processes"):
            continue
        print(f"  {key:<44} {val:.4g}" if isinstance(val, float) else f"  {key:<44} {val}")
    for key, t in res.get("targets", {}).items():
        verdict = "not judged (--quick)" if t["met"] is None else ("met" if t["met"] else "NOT met")
        print(f"  target {key} {t['op']} {t['value']:g}: {verdict}")


def bench_command(args: argparse.Namespace) -> int:
    """``hetdat bench``: print a table, or JSON with ``--json``; ``starts`` exits 1 if a start never came up."""
    if args.what == "starts":
        from sim.bench.starts import starts_command

        return starts_command(args)
    res = run_benchmark(args)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print_table(res)
    # a benchmark times runs and judges no result: the step check of hetdat sim would only time itself
    print("  step not checked: a benchmark times its runs and reports no result (hetdat sim checks the step)")
    return 0
