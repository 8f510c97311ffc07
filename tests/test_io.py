"""harness.io: atomic writes that are crash- and symlink-safe, JSON Lines with one-line errors."""

import os

import pytest

from harness.io import InputError, read_jsonl, write_atomic, write_text_atomic
from harness.machine import versions


def test_write_atomic_replaces_the_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "data.json"
    path.write_text("old")
    write_atomic(path, b"new")
    assert path.read_bytes() == b"new"
    write_text_atomic(path, "newer")
    assert path.read_text() == "newer"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.json"]


def test_write_atomic_makes_missing_folders(tmp_path):
    write_atomic(tmp_path / "a" / "b" / "file", b"x")
    assert (tmp_path / "a" / "b" / "file").read_bytes() == b"x"


def test_write_atomic_gives_the_mode_open_would(tmp_path):
    (tmp_path / "plain").write_bytes(b"")
    write_atomic(tmp_path / "atomic", b"")
    assert (tmp_path / "atomic").stat().st_mode == (tmp_path / "plain").stat().st_mode


def test_write_atomic_does_not_write_through_a_planted_symlink(tmp_path):
    target = tmp_path / "elsewhere"
    target.write_bytes(b"precious")
    path = tmp_path / "data.json"
    (tmp_path / ".data.json.tmp").symlink_to(target)  # the old fixed temporary name
    write_atomic(path, b"new")
    assert path.read_bytes() == b"new" and not path.is_symlink()
    assert target.read_bytes() == b"precious"
    assert os.readlink(tmp_path / ".data.json.tmp") == str(target)


def test_write_atomic_removes_its_temporary_on_failure(tmp_path, monkeypatch):
    def fail(*args):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        write_atomic(tmp_path / "data.json", b"new")
    assert list(tmp_path.iterdir()) == []


def test_read_jsonl_yields_per_line_errors(tmp_path):
    path = tmp_path / "p.jsonl"
    path.write_text('{"a": 1}\n\n[1]\n{bad\n')
    lines = list(read_jsonl(path))
    assert lines[0] == (1, {"a": 1}, None)
    assert lines[1] == (3, None, "expected a JSON object")
    assert lines[2][0] == 4 and lines[2][1] is None and lines[2][2].startswith("not valid JSON")


def test_read_jsonl_refuses_an_unreadable_or_non_utf8_file(tmp_path):
    with pytest.raises(InputError, match="cannot read .*missing.jsonl: No such file"):
        list(read_jsonl(tmp_path / "missing.jsonl"))
    path = tmp_path / "latin1.jsonl"
    path.write_bytes('{"id": "M\u00fcller"}\n'.encode("latin-1"))
    with pytest.raises(InputError, match="not UTF-8") as err:
        list(read_jsonl(path))
    assert "\n" not in str(err.value)


def test_versions_name_python_and_the_packages():
    v = versions()
    assert v["python"] and {"numpy", "casadi", "pyarrow", "torch", "rmpc-harness"} <= set(v)
