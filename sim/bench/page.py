"""``python -m sim.bench.page``: the guide's benchmark page, generated from the benchmark files of ``docs/bench/``.

Each file is named ``BENCHMARK-YYYY-MM-DD[-x].json`` (what ``hetdat bench ... --json`` printed
that day; ``-b`` after ``-a``, any letter after none). The newest file of each benchmark gives
its section: the targets not met said first, then each target with its figure and the verdict
(judged again by :func:`sim.bench.common.judge`, none for a quick run), then every other
figure, the date (the file's ``date`` field, else its name's) and the machine (its ``machine``
field). ``make docs`` writes the page; ``--check`` exits 1 when the page on disk differs, and
``tests/test_bench_page.py`` fails then, so no figure on the page differs from its file.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sim.bench.common import judge

DOCS = Path(__file__).resolve().parents[2] / "docs"
BENCH_DIR = DOCS / "bench"
PAGE = DOCS / "guide" / "benchmarks.md"
NAME = re.compile(r"(?P<bench>[a-z][a-z0-9-]*?)-(?P<date>\d{4}-\d{2}-\d{2})(?:-(?P<suffix>[a-z]+))?\.json")
# Keys that hold the runs behind a figure, the machine, the verdicts or lists: not figures.
NOT_FIGURES = ("targets", "machine", "date", "starts", "failed_folders", "links_with_loss", "processes")


@dataclass(frozen=True)
class BenchFile:
    """One benchmark file: its path, benchmark, date and the order of files of one day."""

    path: Path
    bench: str
    date: str
    suffix: str

    @classmethod
    def of(cls, path: Path) -> BenchFile:
        """The file at ``path``; a ValueError naming it when its name is not ``BENCHMARK-YYYY-MM-DD[-x].json``."""
        m = NAME.fullmatch(path.name)
        if m is None:
            raise ValueError(f"{path}: a benchmark file is named BENCHMARK-YYYY-MM-DD[-x].json (rename it)")
        return cls(path, m["bench"], m["date"], m["suffix"] or "")


def by_benchmark(folder: Path) -> dict[str, list[BenchFile]]:
    """The files of ``folder`` by benchmark (sorted by name), each list newest first."""
    out: dict[str, list[BenchFile]] = {}
    for path in sorted(folder.glob("*.json")):
        f = BenchFile.of(path)
        out.setdefault(f.bench, []).append(f)
    return {b: sorted(fs, key=lambda f: (f.date, f.suffix), reverse=True) for b, fs in sorted(out.items())}


def fmt(v: Any) -> str:
    """A figure as the page shows it: four significant digits, JSON's words for the rest."""
    if isinstance(v, bool) or v is None:
        return json.dumps(v)
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list | tuple):
        return "[" + ", ".join(fmt(x) for x in v) + "]"
    return str(v)


def figures(data: Mapping[str, Any]) -> dict[str, Any]:
    """A file's figures: its scalars, and one level of tables of scalars as ``key.sub``; no runs, no lists."""
    out: dict[str, Any] = {}
    for key, v in data.items():
        if key in NOT_FIGURES or isinstance(v, list):  # the lists: each run behind a median, the probes
            continue
        if isinstance(v, Mapping):
            out.update({f"{key}.{k}": x for k, x in v.items() if not isinstance(x, Mapping | list)})
        else:
            out[key] = v
    return out


def verdicts(data: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """Each target of a file with ``met`` judged again from its figure (None for a quick run or no figure)."""
    targets = data.get("targets") or {}
    figs = {k: data.get(k) for k in targets}
    return judge({k: (t["op"], t["value"]) for k, t in targets.items()}, figs, not data.get("quick", False))


def verdict_text(t: Mapping[str, Any], quick: bool) -> str:
    """A target's verdict in words."""
    if t["met"] is None:
        return "not judged (quick run)" if quick else "no figure"
    return "met" if t["met"] else "**NOT met**"


def section(files: Sequence[BenchFile]) -> list[str]:
    """The page's section of one benchmark, from its newest file (the others named)."""
    f = files[0]
    data = json.loads(f.path.read_text())
    quick = bool(data.get("quick", False))
    judged = verdicts(data)
    missed = [k for k, t in judged.items() if t["met"] is False]
    machine = data.get("machine") or {}
    lines = [f"## {f.bench}", ""]
    if missed:
        lines += [f"**Targets not met: {', '.join(f'`{k}`' for k in missed)}.**", ""]
    if data.get("diverged") is True or data.get("complete") is False:
        lines += ["**The run diverged or did not complete: its figures are not a working run's.**", ""]
    if data.get("failed"):
        lines += [f"**{data['failed']} of {data.get('runs', '?')} starts never came up.**", ""]
    lines += [
        f"From [`{f.path.name}`](../bench/{f.path.name}), {data.get('date', f.date)}"
        + (", a quick run (smaller workloads: no target judged)" if quick else "")
        + ". Machine: "
        + (", ".join(f"{k} {fmt(v)}" for k, v in machine.items()) or "not recorded")
        + ".",
        "",
    ]
    if len(files) > 1:
        lines += ["Earlier files: " + ", ".join(f"[`{g.path.name}`](../bench/{g.path.name})" for g in files[1:]), ""]
    figs = figures(data)
    if judged:
        lines += ["| target | figure | must be | verdict |", "|---|---|---|---|"]
        order = sorted(judged, key=lambda k: judged[k]["met"] is not False)  # the missed first
        for k in order:
            t = judged[k]
            lines.append(f"| `{k}` | {fmt(data.get(k))} | {t['op']} {fmt(t['value'])} | {verdict_text(t, quick)} |")
        lines.append("")
    rest = {k: v for k, v in figs.items() if k not in judged}
    if rest:
        lines += ["| figure | value |", "|---|---|", *(f"| `{k}` | {fmt(v)} |" for k, v in rest.items()), ""]
    return lines


def render(folder: Path = BENCH_DIR) -> str:
    """The whole page for the files of ``folder``."""
    groups = by_benchmark(folder)
    lines = [
        "# Benchmarks",
        "",
        "<!-- Generated by `python -m sim.bench.page` (make docs) from docs/bench/*.json: do not edit. -->",
        "",
        "Generated from the newest file of each benchmark in `docs/bench/` (what `hetdat bench NAME --json` "
        "printed; `hetdat bench starts` for the `starts-*` files). A target's verdict is judged again from "
        "its figure; a figure whose runs the file lists (`NAME_runs`) is their median. What each figure "
        "measures is in the benchmark's module (`sim/bench/NAME.py`); what the figures decided is in the "
        "decisions.",
        "",
        "| benchmark | newest file | targets met | targets not met |",
        "|---|---|---|---|",
    ]
    for bench, files in groups.items():
        data = json.loads(files[0].path.read_text())
        judged = verdicts(data)
        met = sum(t["met"] is True for t in judged.values())
        missed = [k for k, t in judged.items() if t["met"] is False]
        counts = f"{met} of {len(judged)}" if judged else "no targets"
        shown = ", ".join(f"`{k}`" for k in missed) or ("none" if judged else "")
        lines.append(f"| [{bench}](#{bench}) | `{files[0].path.name}` | {counts} | {shown} |")
    lines.append("")
    for files in groups.values():
        lines += section(files)
    return "\n".join(lines).rstrip("\n") + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Write the page (or, with ``--check``, exit 1 when the page on disk differs from its files)."""
    parser = argparse.ArgumentParser(prog="python -m sim.bench.page", description=__doc__.splitlines()[0])
    parser.add_argument("--bench", type=Path, default=BENCH_DIR, help="the folder of the benchmark files")
    parser.add_argument("--out", type=Path, default=PAGE, help="the page to write")
    parser.add_argument("--check", action="store_true", help="exit 1 if the page differs from what the files give")
    args = parser.parse_args(argv)
    try:
        text = render(args.bench)
    except (ValueError, KeyError, json.JSONDecodeError) as exc:
        print(f"sim.bench.page: {exc}", file=sys.stderr)
        return 2
    if args.check:
        if not args.out.is_file() or args.out.read_text() != text:
            print(f"{args.out} differs from {args.bench}: run python -m sim.bench.page", file=sys.stderr)
            return 1
        return 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
