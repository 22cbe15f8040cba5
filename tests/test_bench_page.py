"""The generated benchmark page (docs/guide/benchmarks.md) shows the figures of its benchmark files."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from sim.bench import page
from sim.bench.page import BENCH_DIR, PAGE, by_benchmark, render


def test_the_committed_page_is_what_the_benchmark_files_give() -> None:
    want, got = render(BENCH_DIR).splitlines(), PAGE.read_text().splitlines()
    differ = [
        f"line {i}: page {a!r}, files {b!r}" for i, (a, b) in enumerate(zip(got, want, strict=False), 1) if a != b
    ]
    assert (differ, len(got)) == ([], len(want)), "run `python -m sim.bench.page` (make docs):\n" + "\n".join(
        differ[:20]
    )


def rows(text: str, bench: str) -> dict[str, str]:
    """The first two cells of every table row of ``bench``'s section of the page text."""
    body = text.split(f"\n## {bench}\n", 1)[1].split("\n## ", 1)[0]
    return {m[1]: m[2] for m in re.finditer(r"^\| `([^`]+)` \| ([^|]+) \|", body, re.MULTILINE)}


def test_every_figure_on_the_page_is_its_newest_files_to_four_digits() -> None:
    """Read back from the page, not regenerated: each figure equals its file's (as shown, 4 digits)."""
    text = PAGE.read_text()
    checked = 0
    for bench, files in by_benchmark(BENCH_DIR).items():
        data = json.loads(files[0].path.read_text())
        for key, shown in rows(text, bench).items():
            top, _, sub = key.partition(".")
            value = data[top][sub] if sub else data[top]
            if isinstance(value, float):
                assert float(shown) == pytest.approx(value, rel=5e-4), f"{bench} {key}: page {shown}, file {value}"
                checked += 1
            else:
                assert shown.strip() == (
                    json.dumps(value) if value is None or isinstance(value, bool) else str(value)
                ), (
                    bench,
                    key,
                )
    assert checked > 50


def test_a_changed_figure_makes_the_page_differ_and_the_check_fail(tmp_path: Path) -> None:
    folder = tmp_path / "bench"
    shutil.copytree(BENCH_DIR, folder)
    out = tmp_path / "benchmarks.md"
    assert page.main(["--bench", str(folder), "--out", str(out)]) == 0
    assert page.main(["--bench", str(folder), "--out", str(out), "--check"]) == 0
    newest = by_benchmark(folder)["sweep"][0].path
    data = json.loads(newest.read_text())
    data["cells_per_minute"] = 150.0  # now under its target of 200
    newest.write_text(json.dumps(data))
    assert page.main(["--bench", str(folder), "--out", str(out), "--check"]) == 1
    text = render(folder)
    assert rows(text, "sweep")["cells_per_minute"] == "150"
    assert "**Targets not met: `cells_per_minute`.**" in text.split("\n## sweep\n")[1]  # said first


def test_the_newest_file_of_a_day_is_the_last_letter(tmp_path: Path) -> None:
    for name in (
        "engine-2026-12-20.json",
        "engine-2026-12-20-c.json",
        "engine-2026-12-19-z.json",
        "net-2026-12-01.json",
    ):
        (tmp_path / name).write_text("{}")
    got = {b: [f.path.name for f in fs] for b, fs in by_benchmark(tmp_path).items()}
    assert got == {
        "engine": ["engine-2026-12-20-c.json", "engine-2026-12-20.json", "engine-2026-12-19-z.json"],
        "net": ["net-2026-12-01.json"],
    }


def test_a_file_not_named_as_the_page_reads_them_is_refused_by_name(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "engine-latest.json").write_text("{}")
    assert page.main(["--bench", str(tmp_path), "--out", str(tmp_path / "p.md")]) == 2
    assert "engine-latest.json: a benchmark file is named BENCHMARK-YYYY-MM-DD[-x].json" in capsys.readouterr().err


def test_a_quick_run_is_judged_nothing(tmp_path: Path) -> None:
    data = {"x": 1.0, "quick": True, "targets": {"x": {"op": "<=", "value": 2.0, "met": None}}}
    (tmp_path / "engine-2026-12-25.json").write_text(json.dumps(data))
    text = render(tmp_path)
    assert "| `x` | 1 | <= 2 | not judged (quick run) |" in text
