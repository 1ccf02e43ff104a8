"""The code blocks of the README and of the docs pages, and a runner that executes one block as
the interactive interpreter would (for tests/test_readme.py and tests/test_docs.py).

A block is a fenced ```python (or ```sh) block of a Markdown file. An HTML comment on the line
just before a block's fence says how the tests treat it (``docs-test`` or, the same,
``readme-test``):

- ``<!-- docs-test: needs MODULE -->``: the block needs an optional extra; the test skips it,
  naming MODULE, only where MODULE cannot be imported.
- ``<!-- docs-test: torchrun N -->``: the block is a script for ``torchrun``; the test runs it
  in N processes (``torch.distributed.run --standalone --nproc_per_node=N``).

Blocks that need long training are shell blocks (```sh), which the tests read but do not run.

Run as a script (``python tests/readme_blocks.py FILE.md LINE``), it executes the Python block
whose fence opens on LINE, one top-level statement at a time in the interpreter's interactive
mode: every expression statement's value is echoed as the REPL would echo it, and an echo
longer than MAX_ECHO characters fails the run (exit status 3), so that no call shown in the
docs floods a REPL. Tracebacks name the Markdown file and its line numbers. Apart from the echo
this is how ``python block.py`` runs the block: ``__name__ == "__main__"``, ``sys.argv[0]`` the
Markdown file, and the working directory first on ``sys.path`` (not this folder).
"""

from __future__ import annotations

import ast
import dataclasses
import re
import subprocess
import sys
from pathlib import Path

MAX_ECHO = 1000  # characters: about a dozen lines of a terminal
TIMEOUT_S = 300  # a hung block fails instead of stalling the suite; not a speed goal

FENCE = re.compile(r"^```(\w*)[ \t]*$")
DIRECTIVE = re.compile(r"^<!--\s*(?:docs|readme)-test:\s*(.*?)\s*-->\s*$")
HEADING = re.compile(r"^#+\s+(.*)$")
SHELL_LANGUAGES = ("sh", "bash", "shell", "console")


@dataclasses.dataclass(frozen=True)
class Block:
    """One fenced code block: its language, its code, the line of its opening fence, the
    section it is in and its directive (``("needs", "placo")``, or None)."""

    language: str
    code: str
    line: int
    section: str
    directive: tuple[str, str] | None

    @property
    def first_code_line(self) -> int:
        return self.line + 1


def parse_directive(text: str, line: int, name: str = "README.md") -> tuple[str, str]:
    """``needs MODULE`` or ``torchrun N``; anything else is an error naming the line."""
    words = text.split()
    if len(words) == 2 and words[0] == "needs" and re.fullmatch(r"[\w.]+", words[1]):
        return ("needs", words[1])
    if len(words) == 2 and words[0] == "torchrun" and words[1].isdigit() and int(words[1]) >= 1:
        return ("torchrun", words[1])
    raise ValueError(f"{name} line {line}: unknown docs-test directive {text!r}")


def blocks(text: str, name: str = "README.md") -> list[Block]:
    """Every fenced block of a Markdown text, in order (``name`` is for error messages)."""
    found: list[Block] = []
    lines = text.splitlines()
    section, i = "top", 0
    while i < len(lines):
        heading, fence = HEADING.match(lines[i]), FENCE.match(lines[i])
        if heading:
            section = heading.group(1).strip()
        if not fence:
            i += 1
            continue
        start = i
        end = next((j for j in range(i + 1, len(lines)) if lines[j].startswith("```")), None)
        if end is None:
            raise ValueError(f"{name} line {start + 1}: a code block that never closes")
        match = DIRECTIVE.match(lines[start - 1]) if start else None
        directive = parse_directive(match.group(1), start, name) if match else None
        code = "\n".join(lines[start + 1 : end]) + "\n"
        found.append(Block(fence.group(1), code, start + 1, section, directive))
        i = end + 1
    return found


def directives(text: str) -> list[tuple[int, str]]:
    """``(line, text)`` of every docs-test comment (each must sit just before a fence)."""
    return [
        (n, m.group(1))
        for n, line in enumerate(text.splitlines(), start=1)
        if (m := DIRECTIVE.match(line))
    ]


PROGRAM = re.compile(r"(?<![\w./-])(python3?|pip|torchrun)(?![\w.-])")


def commands_outside_the_venv(line: str) -> list[str]:
    """Programs a shell line runs without ``.venv/bin/`` (the system Python has none of the
    packages); a comment's words are prose, except after ``# =`` (what a make target runs)."""
    code, _, comment = line.partition("#")
    checked = code + (comment if comment.lstrip().startswith("=") else "")
    return [m.group(1) for m in PROGRAM.finditer(checked)]


def block_command(path: Path, block: Block) -> list[str]:
    """The command that runs ``block`` of ``path`` with this runner (under torchrun if its
    directive says so)."""
    command = [sys.executable, str(Path(__file__).resolve()), str(path), str(block.line)]
    kind, value = block.directive or ("", "")
    if kind == "torchrun":
        launcher = ["-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={value}"]
        command[1:1] = launcher
    return command


def run_command(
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


class _Echo:
    """The interactive interpreter's display hook, with a limit on what it prints."""

    def __init__(self) -> None:
        self.longest = (0, 0)  # (characters, line)
        self.line = 0

    def __call__(self, value: object) -> None:
        if value is None:
            return
        text = repr(value)
        print(text if len(text) <= 200 else f"{text[:200]}... ({len(text)} characters)")
        self.longest = max(self.longest, (len(text), self.line))


def check_runs_on_its_own(path: Path, block: Block, tmp_path: Path, name: str) -> None:
    """Run ``block`` of the document ``path`` (called ``name`` in messages) in a fresh
    interpreter in an empty folder under ``tmp_path``; skip it when a module it ``needs`` is
    not installed; fail with its output when it exits non-zero."""
    import importlib.util
    import os

    import pytest

    kind, value = block.directive or ("", "")
    if kind == "needs" and importlib.util.find_spec(value) is None:
        pytest.skip(f"{name} line {block.line}: needs {value}, which is not installed")
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}  # -n 2 on 2 cores
    work = tmp_path / "cwd"
    work.mkdir()
    status, out, err = run_command(block_command(path, block), work, env, tmp_path / "output")
    assert status == 0, (
        f"{name} block at line {block.line} ({block.section}) exited {status}\n"
        f"--- stdout\n{out[-4000:]}\n--- stderr\n{err[-8000:]}"
    )


def run(document: Path, line: int) -> int:
    """Execute the Python block opening on ``line`` of ``document``; the exit status."""
    text = document.read_text()
    chosen = [b for b in blocks(text, document.name) if b.line == line and b.language == "python"]
    if not chosen:
        print(f"no python block opens on line {line} of {document}", file=sys.stderr)
        return 2
    tree = ast.parse(chosen[0].code, filename=str(document))
    ast.increment_lineno(tree, chosen[0].line)
    echo = _Echo()
    namespace = {"__name__": "__main__", "__builtins__": __builtins__}
    sys.argv = [str(document)]
    sys.path[0] = ""  # the working directory, as for a script run from there
    sys.displayhook = echo
    for statement in tree.body:
        echo.line = statement.lineno
        code = compile(ast.Interactive(body=[statement]), str(document), "single")
        exec(code, namespace)
    length, where = echo.longest
    if length > MAX_ECHO:
        print(
            f"{document.name} line {where}: in a REPL this statement echoes {length} characters "
            f"(more than {MAX_ECHO}): assign its value, or give its type a short repr",
            file=sys.stderr,
        )
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(run(Path(sys.argv[1]).resolve(), int(sys.argv[2])))
