"""``hetdat report``: write ``report.md``, ``report.json`` and the figures of the sections, in order."""

from __future__ import annotations

import argparse
import json
import re
from collections.abc import Sequence
from pathlib import Path

from sim.study.crossover import crossovers
from sim.study.dataset import merge_sweeps, read_sweep
from sim.study.envelope import envelope_block
from sim.study.report.abstract import QUESTION, abstract
from sim.study.report.asymmetric import asym_section
from sim.study.report.checked import broken_first, folder_checks, skipped_lead
from sim.study.report.comm_maps import comm_maps
from sim.study.report.convergence import convergence_section
from sim.study.report.cost import cost_section
from sim.study.report.crossings import crossover_section
from sim.study.report.draw import line_figure
from sim.study.report.envelope import envelope_section
from sim.study.report.realtime import realtime_section
from sim.study.report.sweeps import check_text, merge_text, sweeps_table, team_text
from sim.study.report.text import DELAY_KEYS, LOSS_KEY, TRACK, Section
from sim.study.report.tradeoff import map_sections
from sim.study.store import write_shared


def write_report(dirs: Sequence[str | Path], out: str | Path | None = None) -> Path:
    """Write ``report.md``, ``report.json`` and the figures for the sweep folders ``dirs``; return the report's path.

    The folders that share the first one's scenario are merged (:func:`sim.study.dataset.merge_sweeps`);
    every finding is computed from that data set.
    """
    sweeps = [read_sweep(d) for d in dirs]
    dest = Path(out) if out is not None else sweeps[0].path
    dest.mkdir(parents=True, exist_ok=True)
    mg = merge_sweeps(sweeps)
    main = mg.data
    sections: list[Section] = []
    skipped: list[str] = []
    headline: list[str] = []
    rt_sec, rt_lead, rt_json = realtime_section(main)  # realtime runs beside their twins: what broke there, first
    if rt_sec is not None:
        sections.append(rt_sec)
    dkey = main.key(*DELAY_KEYS)
    for key, fig in ((dkey, "error_vs_delay.png"), (LOSS_KEY if LOSS_KEY in main.grid else None, "error_vs_loss.png")):
        if key is None:
            skipped.append(f"{fig}: no comm delay or loss grid key")
            continue
        sections.append(line_figure(main, key, dest, fig))
    found = crossovers(main)
    sec, why, facts = crossover_section(main, found)
    if sec is None:
        skipped.append(f"crossovers: {why}")
    else:
        sections.append(sec)
        headline += facts
    sec, _, facts = envelope_section(main)  # each algorithm at its best tuning; none when no tuning key is swept
    if sec is not None:
        sections.append(sec)
        headline += facts
    maps, map_json = comm_maps(main, dest)
    sections += maps
    if not maps:
        skipped.append("comm maps: they need two comm keys with two or more values each, and both algorithms")
    secs, why, map_facts = map_sections(main, dest, "tradeoff_map.png")  # one map per adaptation law
    if not secs:
        skipped.append(f"tradeoff_map.png: {why}")
    else:
        sections += secs
        headline += map_facts
    sec, why, facts, drifts = asym_section([main], dest, "asymmetric_loss.png")
    if sec is None:
        skipped.append(f"asymmetric_loss.png: {why}")
    else:
        sections.append(sec)
        headline += facts[:1]  # marked by its own runs (the symmetric run and the one-way run it compares)
    # each finding is marked converged or not by its own runs; the cost (counted, not integrated) is not
    lead = [*skipped_lead(folder_checks(main), len(main.folders) or 1), *rt_lead]
    headline = [*lead, *broken_first(headline)]
    abs_lines, abs_json = abstract(main, found, lead)
    conv = convergence_section(main)
    if conv is not None:
        sections.append(conv)
    sec, cost_facts = cost_section(main, dest, "cost.png")
    sections.append(sec)
    headline += [f + "." for f in cost_facts]
    parts = [
        f"# Sensing versus communication: {main.manifest.get('name', main.path.name)}",
        "",
        f"## Abstract: {QUESTION}",
        "",
        *(f"- {ln}" for ln in abs_lines),
        "",
        "## The sweeps",
        "",
        "Written by `hetdat report " + " ".join(str(s.path) for s in sweeps) + f" --out {dest}`. Every number in "
        "this report is computed from the folders' `results.json`; nothing is typed in. The numbers are also in "
        "`report.json`.",
        "",
        sweeps_table(sweeps),
        "",
        *(f"- {ln}" for ln in check_text(sweeps)),
        "",
        f"The team: {team_text(main)}.",
        *(["", *merge_text(mg)] if merge_text(mg) else []),
        "",
        "## Findings",
        "",
        *(f"- {h}" for h in headline),
    ]
    for s in sections:
        parts += ["", f"## {s.title}", "", s.text]
    if skipped:
        parts += ["", "## Not drawn", "", *(f"- {s}" for s in skipped)]
    path = dest / "report.md"
    write_shared(path, "\n".join(parts) + "\n")
    summary = {
        "schema": 1,
        "name": main.manifest.get("name"),
        "team": main.team,
        "folders": [str(s.path) for s in sweeps],
        "merged": mg.merged,
        "not_merged": mg.left_out,
        "duplicate_runs": mg.duplicates,
        "stream_versions": mg.stream_versions,
        "grid": main.grid,
        "metric": TRACK,
        "abstract": abs_json,
        "crossovers": [f.as_json() for f in found],
        "envelope": envelope_block(main),
        "comm_maps": map_json,
        "lossy_links": drifts,
        "realtime": rt_json,
        "findings": headline,
        "not_drawn": skipped,
    }
    write_shared(dest / "report.json", json.dumps(summary, indent=1, default=str) + "\n")
    return path


def figures_named(report: str) -> list[str]:
    """The image files a report's Markdown names."""
    return re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)


def report_command(args: argparse.Namespace) -> int:
    """``hetdat report DIR [DIR ...] [--out OUT]``."""
    path = write_report(args.dirs, args.out)
    names = figures_named(path.read_text())
    print(f"hetdat report: wrote {path} and {len(names)} figures: {', '.join(names)}")
    return 0
