"""The cost section: the messages and bytes each agent takes in (sensing) or sends (comm), per distinct cost."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from sim.study import figures
from sim.study.dataset import Sweep
from sim.study.report.draw import ALG_COLOURS
from sim.study.report.text import Section, fmt, fmt_value, short_key


def cost_section(sw: Sweep, out: Path, name: str) -> tuple[Section, list[str]]:
    """The cost section, drawn as ``out / name``, and its findings: a line per algorithm and distinct cost."""
    cols = ("sensing_msgs_per_agent_s", "comm_msgs_per_agent_s", "sensing_bytes_per_agent_s", "comm_bytes_per_agent_s")
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in sw.rows:
        if any(r.get(c) is None for c in cols):
            continue
        groups.setdefault((r["algorithm"], *(round(r[c], 6) for c in cols)), []).append(r)
    entries = []
    for key, rs in sorted(groups.items()):
        alg = key[0]
        alg_rows = [r for r in sw.rows if r["algorithm"] == alg]
        label_keys = [
            k
            for k in sw.keys
            if k != "algorithm.id"
            and len({json.dumps(r[k]) for r in rs}) == 1
            and len({json.dumps(r[k]) for r in alg_rows}) > 1
        ]
        label = f"Algorithm {alg}" + "".join(f", {short_key(k)} {fmt_value(k, rs[0][k])}" for k in label_keys)
        entries.append((label, alg, rs[0]))
    fig, axes = figures.new_figure(10, 1.4 + 0.25 * len(entries), ncols=2, sharey=True)
    y = np.arange(len(entries))
    for ax, kind in zip(axes, ("msgs", "bytes"), strict=True):
        unit = 1.0 if kind == "msgs" else 1e3  # kB: byte counts in the 1e5 crowd the axis
        vals = [(e[2][f"sensing_{kind}_per_agent_s"] + e[2][f"comm_{kind}_per_agent_s"]) / unit for e in entries]
        ax.barh(y, vals, color=[ALG_COLOURS.get(e[1], "grey") for e in entries])
        ax.set_yticks(y, [e[0] for e in entries], fontsize=7)
        ax.set_xlabel("messages per agent per second" if kind == "msgs" else "kB per agent per second (payload)")
        ax.grid(alpha=0.3, axis="x")
    axes[1].tick_params(labelleft=False)  # the same rows as the left panel, named there
    fig.suptitle("Cost: what each agent takes in (sensing) or sends (comm)", fontsize=9)
    figures.save(fig, out, name)
    table = [
        "| run | sensing measurements /agent/s | comm messages /agent/s | comm bytes /agent/s |",
        "|---|---|---|---|",
    ]
    facts = []
    for label, _alg, r in entries:
        table.append(
            f"| {label} | {fmt(r['sensing_msgs_per_agent_s'], 4)} | {fmt(r['comm_msgs_per_agent_s'], 4)} | "
            f"{fmt(r['comm_bytes_per_agent_s'], 4)} |"
        )
        facts.append(
            f"{label}: {fmt(r['sensing_msgs_per_agent_s'], 4)} measurements and "
            f"{fmt(r['comm_msgs_per_agent_s'], 4)} messages ({fmt(r['comm_bytes_per_agent_s'], 4)} bytes) "
            "per agent per second"
        )
    text = (
        f"![cost]({name})\n\n"
        "Counted from the runs' offered messages: Algorithm 1 senses each neighbour once every `every` steps "
        "(nothing goes on a wire, so 0 bytes); Algorithm 2 sends one filter message to each neighbour at every "
        "control update, lost or not, of the mean msgpack payload of such a message (transport framing not "
        "counted).\n\n" + "\n".join(table)
    )
    return Section("Cost", text, [name]), facts
