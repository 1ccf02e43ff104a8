"""results/README.md indexes results/: every folder and table under results/ is named there
(run folders through their group), every path it names exists, and no two tables share a file
name; git ignores no file under results/ (a clean checkout would lack it)."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = "results"
INDEX = "README.md"
DEPTH = 3  # results/ROOT/GROUP/plots: the folders the index names one by one
LISTED_FILES_IN = ("tables", "expert")  # and every file of an archive entry


def named_paths(text: str) -> set[str]:
    """The ``results/...`` paths in the text's code spans, trailing slash dropped."""
    spans = re.findall(r"`([^`]+)`", text)
    found = {m for span in spans for m in re.findall(r"(?<![\w/.-])results/[^\s`]*", span)}
    return {path.rstrip("/") for path in found}


def _expand_braces(pattern: str) -> list[str]:
    match = re.search(r"\{([^{}]*)\}", pattern)
    if match is None:
        return [pattern]
    head, tail = pattern[: match.start()], pattern[match.end() :]
    return [p for alt in match.group(1).split(",") for p in _expand_braces(head + alt + tail)]


def missing_targets(repo: Path, paths: set[str]) -> list[str]:
    """The named paths (globs and ``{a,b}`` allowed) that match nothing under ``repo``."""
    missing = []
    for path in sorted(paths):
        patterns = _expand_braces(path)
        if not all(
            any(repo.glob(p)) if any(c in p for c in "*?[") else (repo / p).exists()
            for p in patterns
        ):
            missing.append(path)
    return missing


def _is_run(folder: Path) -> bool:
    return (folder / "metrics.jsonl").is_file()


def paths_to_index(repo: Path) -> list[str]:
    """What the index must name: every folder down to ``DEPTH`` levels below results/ except
    run folders (their group is named) and what they hold; every file in a ``tables/`` or
    ``expert/`` folder and in an archive entry."""
    results = repo / RESULTS
    wanted = []
    for path in sorted(results.rglob("*")):
        rel = path.relative_to(results)
        if any(_is_run(results.joinpath(*rel.parts[: k + 1])) for k in range(len(rel.parts))):
            continue
        folder = path.is_dir() and len(rel.parts) <= DEPTH
        listed_file = path.is_file() and (
            path.parent.name in LISTED_FILES_IN
            or (len(rel.parts) == 3 and rel.parts[0] == "archive")
        )
        if folder or listed_file:
            wanted.append(path)
    return [p.relative_to(repo).as_posix() for p in wanted]


def unnamed(repo: Path) -> list[str]:
    named = named_paths((repo / RESULTS / INDEX).read_text())
    return [p for p in paths_to_index(repo) if p not in named]


def table_files(repo: Path) -> list[Path]:
    results = repo / RESULTS
    return sorted([*results.glob("*/tables/*.md"), *results.glob("archive/*/*.md")])


def test_every_folder_and_table_under_results_is_in_the_index():
    assert len(paths_to_index(ROOT)) >= 20  # the walk found the tree
    assert unnamed(ROOT) == []


def test_every_path_the_index_names_exists():
    named = named_paths((ROOT / RESULTS / INDEX).read_text())
    assert len(named) >= 20
    assert missing_targets(ROOT, named) == []


def ignored_by_git(repo: Path) -> list[str]:
    """Files under results/ that git ignores: present here, absent from a clean checkout."""
    out = subprocess.run(
        ["git", "ls-files", "--others", "--ignored", "--exclude-standard", RESULTS],
        cwd=repo, capture_output=True, text=True, check=True,
    )  # fmt: skip
    return out.stdout.splitlines()


def test_no_file_under_results_is_ignored_by_git():
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    assert ignored_by_git(ROOT) == []


def test_no_two_tables_share_a_file_name():
    names = [p.name for p in table_files(ROOT)]
    assert len(names) >= 9
    assert sorted({n for n in names if names.count(n) > 1}) == []


def test_the_check_reports_an_unnamed_folder_and_a_dead_path(tmp_path):
    # A small tree: a root with a run group, its plots, a table; an archive entry.
    results = tmp_path / RESULTS
    run = results / "2030-01-01-m" / "task-state-cpu" / "hg-dagger-s0"
    (run / "videos").mkdir(parents=True)
    (run / "metrics.jsonl").write_text("{}\n")
    (run.parent / "plots").mkdir()
    (results / "2030-01-01-m" / "tables").mkdir()
    (results / "2030-01-01-m" / "tables" / "decay-cpu.md").write_text("| |\n")
    (results / "archive" / "old").mkdir(parents=True)
    (results / "archive" / "old" / "decay-cpu-old.md").write_text("| |\n")
    full = [
        "results/2030-01-01-m/", "results/2030-01-01-m/task-state-cpu/",
        "results/2030-01-01-m/task-state-cpu/plots/", "results/2030-01-01-m/tables/",
        "results/2030-01-01-m/tables/decay-cpu.md", "results/archive/",
        "results/archive/old/", "results/archive/old/decay-cpu-old.md",
    ]  # fmt: skip
    index = results / INDEX
    index.write_text("\n".join(f"- `{p}`" for p in full) + "\n")
    assert unnamed(tmp_path) == []  # the run folder and its videos need no entry
    index.write_text("\n".join(f"- `{p}`" for p in full if "plots" not in p) + "\n")
    assert unnamed(tmp_path) == ["results/2030-01-01-m/task-state-cpu/plots"]
    text = "`reproduce.py rmin --out results/2030-01-01-m`"
    text += " `results/2030-01-01-m/task-state-cpu/*-s?`"
    text += " `plot_results.py results/2030-01-01-m/{tables,gone}` `results/nowhere/`"
    assert named_paths(text) == {
        "results/2030-01-01-m", "results/2030-01-01-m/task-state-cpu/*-s?",
        "results/2030-01-01-m/{tables,gone}", "results/nowhere",
    }  # fmt: skip
    assert missing_targets(tmp_path, named_paths(text)) == [
        "results/2030-01-01-m/{tables,gone}", "results/nowhere",
    ]  # fmt: skip
