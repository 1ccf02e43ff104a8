"""The README's code runs as written: every ```python block on its own, in a fresh working
directory, as the interactive interpreter runs it (tests/readme_blocks.py); the shell
commands use the virtual environment's Python; CI's command is the README's test command; the
README stays a short front page whose links lead to files that exist."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tests import readme_blocks

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
TEXT = README.read_text()
BLOCKS = readme_blocks.blocks(TEXT)
PYTHON_BLOCKS = [b for b in BLOCKS if b.language == "python"]
SHELL_BLOCKS = [b for b in BLOCKS if b.language in readme_blocks.SHELL_LANGUAGES]
MAX_LINES = 250


def _block_id(block: readme_blocks.Block) -> str:
    same = [b for b in PYTHON_BLOCKS if b.section == block.section]
    slug = re.sub(r"[^a-z0-9]+", "-", block.section.lower()).strip("-")
    return slug if len(same) == 1 else f"{slug}-{same.index(block) + 1}"


def test_the_readme_has_its_python_blocks():
    # A parser that found nothing would make every test below pass vacuously.
    sections = {b.section for b in PYTHON_BLOCKS}
    assert len(PYTHON_BLOCKS) >= 2
    assert {"Wrap your own U-Net", "Environments"} <= sections


def test_the_readme_is_a_front_page():
    assert len(TEXT.splitlines()) <= MAX_LINES
    # Wrapping your own U-Net is what most readers come for: on the first screen.
    first_screen = "\n".join(TEXT.splitlines()[:80])
    for call in ("dp.modulate(", "dp.set_rank(", "optimizer=", "dp.RankScheduler("):
        assert call in first_screen, call


def test_ci_runs_the_readme_test_command():
    assert "make test" in TEXT
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert "make test" in ci


def test_readme_links_lead_somewhere():
    targets = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", TEXT)
    local = [t for t in targets if not re.match(r"[a-z]+://", t)]
    assert local, "the README links into the docs"
    missing = [t for t in local if not (ROOT / t).exists()]
    assert not missing, f"README links to files that do not exist: {missing}"


def test_every_directive_belongs_to_a_block():
    owned = {b.line - 1 for b in BLOCKS if b.directive is not None}
    stray = [(n, t) for n, t in readme_blocks.directives(TEXT) if n not in owned]
    assert not stray, f"docs-test comments not on the line before a fence: {stray}"


@pytest.mark.parametrize("block", PYTHON_BLOCKS, ids=_block_id)
def test_python_block_runs_on_its_own(block: readme_blocks.Block, tmp_path: Path):
    readme_blocks.check_runs_on_its_own(README, block, tmp_path, "README.md")


@pytest.mark.parametrize(
    ("line", "bad"),
    [
        ("python examples/dagger.py --preset cpu", ["python"]),
        ("torchrun --standalone --nproc_per_node=4 examples/dagger.py", ["torchrun"]),
        ("make demo   # = python examples/dagger.py", ["python"]),
        (".venv/bin/python examples/dagger.py --preset cpu", []),
        (".venv/bin/torchrun --nnodes=2 examples/dagger.py", []),
        ("# two machines: the same torchrun command on both", []),
    ],
)
def test_the_venv_check_itself(line, bad):
    assert readme_blocks.commands_outside_the_venv(line) == bad


def test_shell_blocks_run_the_venv_python():
    assert SHELL_BLOCKS
    offenders = [
        (block.first_code_line + i, line)
        for block in SHELL_BLOCKS
        for i, line in enumerate(block.code.splitlines())
        if readme_blocks.commands_outside_the_venv(line)
    ]
    assert not offenders, f"shell lines that run the system Python: {offenders}"


def test_inline_commands_run_the_venv_python():
    spans = re.findall(r"`([^`\n]+)`", TEXT)
    offenders = [s for s in spans if re.match(r"(python3?|torchrun) \S", s)]
    assert not offenders, f"inline commands that run the system Python: {offenders}"
