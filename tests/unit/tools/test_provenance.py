"""der/run/provenance.py: what code made a run, read from a real git checkout made for the test."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from der.run.provenance import CODE_FILE, code_provenance, read_code, record_code

pytestmark = pytest.mark.unit


def _git(root: Path, *args: str) -> str:
    who = {f"GIT_{role}_{what}": "t" for role in ("AUTHOR", "COMMITTER") for what in ("NAME", "EMAIL")}
    env = {**who, "HOME": str(root), "PATH": "/usr/bin:/bin"}
    out = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, check=True, env=env)
    return out.stdout.strip()


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_the_commit_and_uncommitted_changes_of_a_checkout_are_recorded(tmp_path: Path) -> None:
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / "a.py").write_text("x = 1\n")
    _git(repo, "add", "a.py")
    _git(repo, "commit", "-qm", "a")
    head = _git(repo, "rev-parse", "HEAD")
    clean = code_provenance(repo)
    assert clean["commit"] == head and clean["dirty"] is False
    assert clean["python"] and clean["cpu"] and clean["libraries"]["numpy"]
    (repo / "new.txt").write_text("untracked files do not make a checkout dirty\n")
    assert code_provenance(repo)["dirty"] is False
    (repo / "a.py").write_text("x = 2\n")
    assert code_provenance(repo)["dirty"] is True
    outside = code_provenance(tmp_path / "not-a-repo")
    assert outside["commit"] is None and outside["dirty"] is None and outside["der"]


def test_each_start_appends_an_entry_and_a_bad_file_reads_as_none(tmp_path: Path) -> None:
    assert read_code(tmp_path) == []
    record_code(tmp_path, resumed=False, root=tmp_path)
    record_code(tmp_path, resumed=True, root=tmp_path)
    entries = read_code(tmp_path)
    assert [e["resumed"] for e in entries] == [False, True] and all(e["started"] for e in entries)
    (tmp_path / CODE_FILE).write_text("{not json")
    assert read_code(tmp_path) == []
    (tmp_path / CODE_FILE).write_text(json.dumps({"commit": "a mapping, not a list"}))
    assert read_code(tmp_path) == []
