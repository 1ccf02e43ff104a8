"""The README's code blocks, and a runner that executes one block as the interactive
interpreter would (for tests/test_readme.py).

A block is a fenced ```python (or ```sh) block of README.md. An HTML comment on the line just
before a block's fence says how the README test treats it:

- ``<!-- readme-test: needs MODULE -->``: the block needs an optional extra; the test skips it,
  naming MODULE, only where MODULE cannot be imported.
- ``<!-- readme-test: torchrun N -->``: the block is a script for ``torchrun``; the test runs
  it in N processes (``torch.distributed.run --standalone --nproc_per_node=N``).

Run as a script (``python tests/readme_blocks.py README.md LINE``), it executes the Python
block whose fence opens on LINE, one top-level statement at a time in the interpreter's
interactive mode: every expression statement's value is echoed as the REPL would echo it, and
an echo longer than MAX_ECHO characters fails the run (exit status 3), so that no call shown in
the README floods a REPL. Tracebacks name README.md and its line numbers. Apart from the echo
this is how ``python block.py`` runs the block: ``__name__ == "__main__"``, ``sys.argv[0]``
the README, and the working directory first on ``sys.path`` (not this folder).
"""

from __future__ import annotations

import ast
import dataclasses
import re
import sys
from pathlib import Path

MAX_ECHO = 1000  # characters: about a dozen lines of a terminal

FENCE = re.compile(r"^```(\w*)[ \t]*$")
DIRECTIVE = re.compile(r"^<!--\s*readme-test:\s*(.*?)\s*-->\s*$")
HEADING = re.compile(r"^#+\s+(.*)$")


@dataclasses.dataclass(frozen=True)
class Block:
    """One fenced code block: its language, its code, the README line of its opening fence,
    the section it is in and its directive (``("needs", "placo")``, or None)."""

    language: str
    code: str
    line: int
    section: str
    directive: tuple[str, str] | None

    @property
    def first_code_line(self) -> int:
        return self.line + 1


def parse_directive(text: str, line: int) -> tuple[str, str]:
    """``needs MODULE`` or ``torchrun N``; anything else is an error naming the line."""
    words = text.split()
    if len(words) == 2 and words[0] == "needs" and re.fullmatch(r"[\w.]+", words[1]):
        return ("needs", words[1])
    if len(words) == 2 and words[0] == "torchrun" and words[1].isdigit() and int(words[1]) >= 1:
        return ("torchrun", words[1])
    raise ValueError(f"README.md line {line}: unknown readme-test directive {text!r}")


def blocks(text: str) -> list[Block]:
    """Every fenced block of a markdown text, in order."""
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
            raise ValueError(f"README.md line {start + 1}: a code block that never closes")
        match = DIRECTIVE.match(lines[start - 1]) if start else None
        directive = parse_directive(match.group(1), start) if match else None
        code = "\n".join(lines[start + 1 : end]) + "\n"
        found.append(Block(fence.group(1), code, start + 1, section, directive))
        i = end + 1
    return found


def directives(text: str) -> list[tuple[int, str]]:
    """``(line, text)`` of every readme-test comment (each must sit just before a fence)."""
    return [
        (n, m.group(1))
        for n, line in enumerate(text.splitlines(), start=1)
        if (m := DIRECTIVE.match(line))
    ]


class _Echo:
    """The interactive interpreter's display hook, with a limit on what it prints."""

    def __init__(self) -> None:
        self.longest = (0, 0)  # (characters, README line)
        self.line = 0

    def __call__(self, value: object) -> None:
        if value is None:
            return
        text = repr(value)
        print(text if len(text) <= 200 else f"{text[:200]}... ({len(text)} characters)")
        self.longest = max(self.longest, (len(text), self.line))


def run(readme: Path, line: int) -> int:
    """Execute the Python block opening on ``line``; the exit status."""
    text = readme.read_text()
    chosen = [b for b in blocks(text) if b.line == line and b.language == "python"]
    if not chosen:
        print(f"no python block opens on line {line} of {readme}", file=sys.stderr)
        return 2
    tree = ast.parse(chosen[0].code, filename=str(readme))
    ast.increment_lineno(tree, chosen[0].line)
    echo = _Echo()
    namespace = {"__name__": "__main__", "__builtins__": __builtins__}
    sys.argv = [str(readme)]
    sys.path[0] = ""  # the working directory, as for a script run from there
    sys.displayhook = echo
    for statement in tree.body:
        echo.line = statement.lineno
        code = compile(ast.Interactive(body=[statement]), str(readme), "single")
        exec(code, namespace)
    length, where = echo.longest
    if length > MAX_ECHO:
        print(
            f"README.md line {where}: in a REPL this statement echoes {length} characters "
            f"(more than {MAX_ECHO}): assign its value, or give its type a short repr",
            file=sys.stderr,
        )
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(run(Path(sys.argv[1]).resolve(), int(sys.argv[2])))
