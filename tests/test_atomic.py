"""The one atomic writer (agents.wire.atomic): whole files or none, named errors, no temporary left."""

from __future__ import annotations

import stat
from pathlib import Path

import pytest

from agents.wire.atomic import atomic_path, shared_mode, write_atomic


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def test_write_replaces_whole_and_leaves_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "a.json"
    target.write_text("old")
    write_atomic(target, "new")
    assert target.read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_private_by_default_shared_on_request(tmp_path: Path) -> None:
    write_atomic(tmp_path / "private", b"x")
    write_atomic(tmp_path / "shared", b"x", share=True)
    assert _mode(tmp_path / "private") == 0o600
    assert _mode(tmp_path / "shared") == shared_mode()


def test_failure_keeps_the_old_file_and_names_the_target(tmp_path: Path) -> None:
    target = tmp_path / "kept.txt"
    target.write_text("before")
    with pytest.raises(OSError) as info, atomic_path(target) as tmp:
        Path(tmp).write_text("half")
        raise OSError(28, "No space left on device")
    assert info.value.errno == 28
    assert info.value.filename == str(target)
    assert target.read_text() == "before"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept.txt"]


def test_other_errors_pass_through_and_clean_up(tmp_path: Path) -> None:
    with pytest.raises(ValueError), atomic_path(tmp_path / "x") as tmp:
        Path(tmp).write_text("half")
        raise ValueError("bad data")
    assert list(tmp_path.iterdir()) == []


def test_parents_created_on_request(tmp_path: Path) -> None:
    target = tmp_path / "a" / "b" / "c.bin"
    with pytest.raises(FileNotFoundError):
        write_atomic(target, b"1")
    write_atomic(target, b"1", parents=True)
    assert target.read_bytes() == b"1"
