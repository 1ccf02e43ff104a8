"""The docs site (docs/, mkdocs.yml) says what the code does: every ```python block of every
page runs on its own, as the README's do (tests/readme_blocks.py); shell lines use the virtual
environment; every page is in the navigation; the API pages name importable, public modules;
the facts the pages state about the command line are the command line's."""

from __future__ import annotations

import importlib
import importlib.util
import re
from pathlib import Path

import pytest

from tests import readme_blocks

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = sorted(DOCS.rglob("*.md"))
BLOCKS = [
    (page, block) for page in PAGES for block in readme_blocks.blocks(page.read_text(), page.name)
]
PYTHON_BLOCKS = [(page, b) for page, b in BLOCKS if b.language == "python"]
SHELL_BLOCKS = [(page, b) for page, b in BLOCKS if b.language in readme_blocks.SHELL_LANGUAGES]


def _page(page: Path) -> str:
    return page.relative_to(DOCS).as_posix()


def _block_id(item: tuple[Path, readme_blocks.Block]) -> str:
    page, block = item
    return f"{_page(page)}:{block.line}"


def test_the_docs_have_their_python_blocks():
    # A parser that found nothing would make every block test below pass vacuously.
    pages = {_page(page) for page, _ in PYTHON_BLOCKS}
    assert {"environments.md", "policy.md", "dagger.md", "multi-gpu.md"} <= pages
    assert len(PYTHON_BLOCKS) >= 8


def test_every_directive_belongs_to_a_block():
    for page in PAGES:
        text = page.read_text()
        owned = {b.line - 1 for b in readme_blocks.blocks(text, page.name) if b.directive}
        stray = [(n, t) for n, t in readme_blocks.directives(text) if n not in owned]
        assert not stray, f"{_page(page)}: docs-test comments not just before a fence: {stray}"


@pytest.mark.parametrize("item", PYTHON_BLOCKS, ids=[_block_id(i) for i in PYTHON_BLOCKS])
def test_python_block_runs_on_its_own(item: tuple[Path, readme_blocks.Block], tmp_path: Path):
    page, block = item
    readme_blocks.check_runs_on_its_own(page, block, tmp_path, _page(page))


def test_shell_blocks_run_the_venv_python():
    assert SHELL_BLOCKS
    offenders = [
        (_page(page), block.first_code_line + i, line)
        for page, block in SHELL_BLOCKS
        for i, line in enumerate(block.code.splitlines())
        if readme_blocks.commands_outside_the_venv(line)
    ]
    assert not offenders, f"shell lines that run the system Python: {offenders}"


def test_inline_commands_run_the_venv_python():
    offenders = [
        (_page(page), span)
        for page in PAGES
        for span in re.findall(r"`([^`\n]+)`", page.read_text())
        if re.match(r"(python3?|torchrun) \S", span)
    ]
    assert not offenders, f"inline commands that run the system Python: {offenders}"


def _nav_pages() -> set[str]:
    """The pages mkdocs.yml's nav lists (its ``- Title: page.md`` lines)."""
    text = (ROOT / "mkdocs.yml").read_text()
    nav = text.split("\nnav:\n", 1)[1].split("\n\n", 1)[0]
    return set(re.findall(r":\s*([\w/.-]+\.md)\s*$", nav, flags=re.M))


def test_every_page_is_in_the_navigation():
    # mkdocs only mentions a page left out of the nav; --strict does not fail on it.
    pages = {_page(page) for page in PAGES}
    nav = _nav_pages()
    assert nav, "no nav entries found in mkdocs.yml"
    assert pages - nav == set(), f"pages missing from mkdocs.yml's nav: {sorted(pages - nav)}"
    assert nav - pages == set(), f"nav entries without a page: {sorted(nav - pages)}"


API_DIRECTIVE = re.compile(r"^:::\s*([\w.]+)\s*$", re.M)


def _api_targets() -> list[tuple[str, str]]:
    return [
        (_page(page), target)
        for page in sorted((DOCS / "api").glob("*.md"))
        for target in API_DIRECTIVE.findall(page.read_text())
    ]


def test_the_api_pages_document_every_package():
    targets = {target for _, target in _api_targets()}
    assert {"drift_envs", "drift_policy"} <= targets


@pytest.mark.parametrize(("page", "target"), _api_targets())
def test_api_targets_are_public_and_importable(page: str, target: str):
    # The reference names packages and public modules only, so that renaming an internal
    # (a module starting with "_") cannot break the docs build.
    assert not any(part.startswith("_") for part in target.split(".")), (page, target)
    parts = target.split(".")
    for cut in range(len(parts), 0, -1):  # the longest importable module prefix
        module_name = ".".join(parts[:cut])
        try:
            obj = importlib.import_module(module_name)
        except ModuleNotFoundError:
            continue
        for attribute in parts[cut:]:
            obj = getattr(obj, attribute)
        return
    pytest.fail(f"{page}: '::: {target}' names nothing importable")


def _plain_roles():
    spec = importlib.util.spec_from_file_location("griffe_roles", DOCS / "griffe_roles.py")
    if spec is None or spec.loader is None or importlib.util.find_spec("griffe") is None:
        pytest.skip("griffe (the docs extra) is not installed")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.plain_roles


def test_sphinx_roles_become_inline_code():
    plain_roles = _plain_roles()
    text = "See :class:`~drift_policy.dagger.DaggerRunner` and :func:`drift_policy.set_rank`."
    assert plain_roles(text) == "See `DaggerRunner` and `drift_policy.set_rank`."
    assert plain_roles("``code`` and :mod:`.layer`") == "``code`` and `.layer`"


def test_the_docs_say_where_demonstrations_are_cached():
    # examples/dagger.py caches them in OUT/demos, one dataset per task, observations, count
    # and drift_envs version; the docs state the pattern, and it must be the real one.
    import drift_envs
    from drift_experiments import PRESETS, parse_settings
    from drift_experiments.demos import demos_path

    text = (DOCS / "dagger.md").read_text()
    pattern = "runs/demos/TASK-OBS-COUNT-envsVERSION.zarr"
    assert pattern in text
    assert "drift_envs' version" in text
    settings = parse_settings(["--preset", "demo"])  # what `make demo` runs, --out runs
    expected = (
        pattern.replace("TASK", "pick_place")
        .replace("OBS", "state")
        .replace("COUNT", str(PRESETS["demo"].demos))
        .replace("VERSION", drift_envs.__version__)
    )
    assert demos_path(settings).as_posix() == expected


RESULTS_FILE = re.compile(r"`(results/[\w./=-]+\.md)`")


def _results_sections() -> list[tuple[str, set[str], list[list[str]]]]:
    """Per section of docs/results.md: its heading, the results files it names, its tables
    (each a list of row lines)."""
    sections: list[tuple[str, set[str], list[list[str]]]] = []
    heading, files, tables, table = "top", set(), [], None
    for line in (DOCS / "results.md").read_text().splitlines():
        if line.startswith("#"):
            sections.append((heading, files, tables))
            heading, files, tables, table = line.lstrip("# "), set(), [], None
        files.update(RESULTS_FILE.findall(line))
        if line.startswith("|"):
            if table is None:
                table = []
                tables.append(table)
            table.append(line.strip())
        else:
            table = None
    sections.append((heading, files, tables))
    return sections


def test_every_results_table_is_its_results_file():
    # A figure on the results page is a copy of the table file named in its section, which
    # examples/reproduce.py --report-only re-renders from the committed runs.
    checked = 0
    for heading, files, tables in _results_sections():
        if not tables:
            continue
        assert files, f"results.md, {heading!r}: a table without the results file it comes from"
        missing = [f for f in files if not (ROOT / f).is_file()]
        assert not missing, f"results.md, {heading!r}: no such results file {missing}"
        lines = {line.strip() for f in files for line in (ROOT / f).read_text().splitlines()}
        for table in tables:
            rows = [row for row in table if row not in lines]
            assert not rows, f"results.md, {heading!r}: rows not in {sorted(files)}: {rows}"
            checked += len(table)
    assert checked >= 40


DOTTED = re.compile(r"`((?:dp|drift_envs|drift_policy|drift_experiments)(?:\.\w+)+)")


def _defines(module: str, names: list[str]) -> bool | None:
    """A module that needs an extra not installed here (LeRobot): whether its source defines
    the first name at top level (its attributes' attributes are not checked); None where
    ``module`` is not such a module (a package above it is what fails to import)."""
    import ast

    try:
        spec = importlib.util.find_spec(module)
    except ImportError:
        return None
    if spec is None or spec.origin is None:
        return False
    tree = ast.parse(Path(spec.origin).read_text())
    defined = {
        target.id if isinstance(target, ast.Name) else getattr(target, "name", None)
        for node in tree.body
        for target in (node.targets if isinstance(node, ast.Assign) else [node])
    }
    return not names or names[0] in defined


def _resolves(path: str) -> bool:
    parts = path.replace("dp.", "drift_policy.", 1).split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ModuleNotFoundError:
            continue
        except ImportError:  # the module exists, its optional dependency does not
            found = _defines(".".join(parts[:cut]), parts[cut:])
            if found is None:
                continue
            return found
        for attribute in parts[cut:]:
            if not hasattr(obj, attribute):
                return False
            obj = getattr(obj, attribute)
        return True
    return False


def test_the_names_in_the_prose_exist():
    # The pages and the README name the API in inline code (`dp.set_rank`,
    # `drift_envs.data`, ...): each name must still be there after a rename.
    texts = {_page(page): page.read_text() for page in PAGES}
    texts["README.md"] = (ROOT / "README.md").read_text()
    names = {(where, name) for where, text in texts.items() for name in DOTTED.findall(text)}
    assert len(names) >= 40
    missing = sorted((where, name) for where, name in names if not _resolves(name))
    assert not missing, f"names in the docs that the code does not have: {missing}"
