"""The README's code runs as written: every ```python block on its own, in a fresh working
directory, as the interactive interpreter runs it (tests/readme_blocks.py); the shell
commands use the virtual environment's Python; the demonstration cache is where the README
says it is."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests import readme_blocks
from tests.dagger.helpers import load_example

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
RUNNER = Path(readme_blocks.__file__)
TEXT = README.read_text()
BLOCKS = readme_blocks.blocks(TEXT)
PYTHON_BLOCKS = [b for b in BLOCKS if b.language == "python"]
SHELL_BLOCKS = [b for b in BLOCKS if b.language in ("sh", "bash", "shell", "console")]
TIMEOUT_S = 300  # a hung block fails instead of stalling the suite; not a speed goal


def _block_id(block: readme_blocks.Block) -> str:
    same = [b for b in PYTHON_BLOCKS if b.section == block.section]
    slug = re.sub(r"[^a-z0-9]+", "-", block.section.lower()).strip("-")
    return slug if len(same) == 1 else f"{slug}-{same.index(block) + 1}"


def test_the_readme_has_its_python_blocks():
    # A parser that found nothing would make every test below pass vacuously.
    assert len(PYTHON_BLOCKS) >= 8
    assert {"Environments", "drift_policy", "DRIFT-DAgger"} <= {b.section for b in PYTHON_BLOCKS}


def test_every_directive_belongs_to_a_block():
    owned = {b.line - 1 for b in BLOCKS if b.directive is not None}
    stray = [(n, t) for n, t in readme_blocks.directives(TEXT) if n not in owned]
    assert not stray, f"readme-test comments not on the line before a fence: {stray}"


@pytest.mark.parametrize("block", PYTHON_BLOCKS, ids=_block_id)
def test_python_block_runs_on_its_own(block: readme_blocks.Block, tmp_path: Path):
    kind, value = block.directive or ("", "")
    if kind == "needs" and importlib.util.find_spec(value) is None:
        pytest.skip(f"README.md line {block.line}: needs {value}, which is not installed")
    command = [sys.executable, str(RUNNER), str(README), str(block.line)]
    if kind == "torchrun":
        launcher = ["-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={value}"]
        command[1:1] = launcher
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}  # -n 2 on 2 cores
    work = tmp_path / "cwd"
    work.mkdir()
    status, out, err = _run(command, work, env, tmp_path / "output")
    assert status == 0, (
        f"README.md block at line {block.line} ({block.section}) exited {status}\n"
        f"--- stdout\n{out[-4000:]}\n--- stderr\n{err[-8000:]}"
    )


def _run(
    command: list[str], cwd: Path, env: dict[str, str], logs: Path
) -> tuple[int | str, str, str]:
    """Exit status, stdout and stderr of ``command``. Output goes to files, not pipes, and a
    command past TIMEOUT_S gets SIGTERM first (torchrun passes it on to its workers, which
    run in sessions of their own and would outlive a SIGKILL of torchrun), then SIGKILL."""
    logs.mkdir()
    with open(logs / "stdout", "w") as out, open(logs / "stderr", "w") as err:
        process = subprocess.Popen(command, cwd=cwd, env=env, stdout=out, stderr=err, text=True)
        try:
            status = process.wait(timeout=TIMEOUT_S)
        except subprocess.TimeoutExpired:
            process.terminate()
            try:
                process.wait(timeout=60)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
            status = f"still running after {TIMEOUT_S} s (stopped)"
    return status, (logs / "stdout").read_text(), (logs / "stderr").read_text()


PROGRAM = re.compile(r"(?<![\w./-])(python3?|pip|torchrun)(?![\w.-])")


def _commands_outside_the_venv(line: str) -> list[str]:
    """Programs a shell line runs without ``.venv/bin/`` (the system Python has none of the
    packages); a comment's words are prose, except after ``# =`` (what a make target runs)."""
    code, _, comment = line.partition("#")
    checked = code + (comment if comment.lstrip().startswith("=") else "")
    return [m.group(1) for m in PROGRAM.finditer(checked)]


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
    assert _commands_outside_the_venv(line) == bad


def test_shell_blocks_run_the_venv_python():
    assert SHELL_BLOCKS
    offenders = [
        (block.first_code_line + i, line)
        for block in SHELL_BLOCKS
        for i, line in enumerate(block.code.splitlines())
        if _commands_outside_the_venv(line)
    ]
    assert not offenders, f"shell lines that run the system Python: {offenders}"


def test_inline_commands_run_the_venv_python():
    spans = re.findall(r"`([^`\n]+)`", TEXT)
    offenders = [s for s in spans if re.match(r"(python3?|torchrun) \S", s)]
    assert not offenders, f"inline commands that run the system Python: {offenders}"


def test_readme_says_where_demonstrations_are_cached():
    # examples/dagger.py caches them in OUT/demos, one dataset per task, observations, count
    # and drift_envs version; the README states the pattern, and it must be the real one.
    import drift_envs

    pattern = "runs/demos/TASK-OBS-COUNT-envsVERSION.zarr"
    assert pattern in TEXT
    assert "drift_envs' version" in TEXT
    dagger = load_example("dagger")
    args = dagger.parse_args(["--preset", "demo"])  # what `make demo` runs, --out runs
    path = dagger.demos_path(args, dagger.resolve(args))
    expected = (
        pattern.replace("TASK", "pick_place")
        .replace("OBS", "state")
        .replace("COUNT", str(dagger.PRESETS["demo"].demos))
        .replace("VERSION", drift_envs.__version__)
    )
    assert path.as_posix() == expected
