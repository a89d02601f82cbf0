"""The code each DVC stage runs, from the static import graph, and the rewrite of dvc.yaml's
code deps to it.

    python tools/dvc_deps.py          # rewrite dvc.yaml's code deps in place
    python tools/dvc_deps.py --check  # exit 1 if dvc.yaml is not up to date

tests/test_dvc_deps.py fails, naming (stage, module), when dvc.yaml misses a file or lists one
more. Only the lines naming a file under ``decamp/`` or ``stages/`` are rewritten, in place and
sorted; comments, params and data deps stay as they are.

Every DVC stage lists the code it runs: its ``deps`` cover the static import graph of its
command.

For each stage of ``dvc.yaml`` the test finds the command's entry, walks the ``decamp``
modules it imports (module-level and function-level imports alike, with :mod:`ast`; importing
``decamp.a.b`` also runs ``decamp/__init__.py`` and ``decamp/a/__init__.py``) and fails,
naming (stage, module), when a module is not covered by one of the stage's deps (the file, or
a folder that holds it). An edit to any of those files then re-runs the stage.

Entries:

- ``decamp <command>`` (and ``decamp viz <command>``): ``decamp/cli.py``, its module-level
  imports, and the imports of the Typer command function, plus those of the ``cli.py``
  helpers it calls (``_fit_line`` ...), not those of the other commands (``cli.py`` imports
  the heavy modules lazily, inside each command);
- ``python stages/train.py <command>``: ``stages/train.py`` (the launcher) and
  ``decamp/__main__.py`` (``python -m decamp``, which it execs), then ``decamp <command>``.

In every other module every import counts, wherever it sits (a function-level import runs
when that function does, and the walk cannot know which functions run), except those under
``if TYPE_CHECKING:``, which never run.

The other way round, a code dep that is not one of those files (a folder, a module the stage
does not import) fails too: dvc.yaml lists files, exactly (its header says why).
"""

from __future__ import annotations

import ast
import functools
import re
import shlex
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]

PACKAGE = "decamp"
CLI = Path("decamp/cli.py")
MAIN = Path("decamp/__main__.py")
LAUNCHER = Path("stages/train.py")
#: A stage's deps that are code (the others are data and models).
CODE_ROOTS = (f"{PACKAGE}/", "stages/")


@dataclass(frozen=True)
class Entry:
    """What a stage's ``cmd`` runs: files executed as they are, and a ``decamp`` command."""

    files: tuple[Path, ...]
    command: tuple[str, ...]  # e.g. ("transform",) or ("viz", "reconstruction")


def module_file(module: str) -> Path | None:
    """``decamp/a/b.py`` or ``decamp/a/b/__init__.py`` for ``decamp.a.b`` (relative to the
    repository); None when it is not a module of the package."""
    parts = module.split(".")
    if parts[0] != PACKAGE:
        return None
    for candidate in (Path(*parts).with_suffix(".py"), Path(*parts) / "__init__.py"):
        if (REPO / candidate).is_file():
            return candidate
    return None


def _package_of(path: Path) -> str:
    """The package a module file's relative imports start from (``decamp.data`` for
    ``decamp/data/transform.py`` and for ``decamp/data/__init__.py``)."""
    return ".".join(path.parent.parts)


def _under_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(nodes: Iterable[ast.AST]) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import statement in ``nodes`` and below them, but not under
    ``if TYPE_CHECKING:``."""
    stack = list(nodes)
    while stack:
        node = stack.pop()
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
            continue
        if isinstance(node, ast.If) and _under_type_checking(node):
            stack.extend(node.orelse)
            continue
        stack.extend(ast.iter_child_nodes(node))


def imported_modules(statements: Iterable[ast.Import | ast.ImportFrom], path: Path) -> set[str]:
    """The ``decamp`` module names the import statements (of the file ``path``) load: the
    module, each ``from m import name`` that is itself a module, and every parent package."""
    found: set[str] = set()
    for node in statements:
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        else:
            base = node.module or ""
            if node.level:
                anchor = _package_of(path).split(".")
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            names = [base, *(f"{base}.{alias.name}" for alias in node.names)]
        for name in names:
            if module_file(name) is None:
                continue
            parts = name.split(".")
            found.update(".".join(parts[:i]) for i in range(1, len(parts) + 1))
    return found


def _parse(path: Path) -> ast.Module:
    return _parse_in(REPO, path)


@functools.cache
def _parse_in(root: Path, path: Path) -> ast.Module:
    return ast.parse((root / path).read_text(), filename=str(path))


def import_closure(start: set[str]) -> set[Path]:
    """The files of ``start`` and of every ``decamp`` module they import, transitively."""
    seen: set[str] = set()
    todo = list(start)
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        path = module_file(name)
        assert path is not None, name
        todo.extend(imported_modules(_imports([_parse(path)]), path) - seen)
    files = {module_file(name) for name in seen}
    return {f for f in files if f is not None}


def _command_name(decorator: ast.expr, function: str) -> tuple[str, str] | None:
    """(Typer app variable, command name) of an ``@app.command(...)`` decorator."""
    if not (isinstance(decorator, ast.Call) and isinstance(decorator.func, ast.Attribute)):
        return None
    if decorator.func.attr != "command" or not isinstance(decorator.func.value, ast.Name):
        return None
    name = function.replace("_", "-")  # Typer's default name of a command
    if decorator.args and isinstance(decorator.args[0], ast.Constant):
        name = str(decorator.args[0].value)
    return decorator.func.value.id, name


def cli_commands(tree: ast.Module) -> dict[tuple[str, ...], ast.FunctionDef]:
    """``("transform",)`` / ``("viz", "reconstruction")`` -> the command function of
    ``cli.py``: the root app is ``app``, each ``app.add_typer(x, name="viz")`` a group."""
    groups: dict[str, tuple[str, ...]] = {"app": ()}
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr == "add_typer"
            and node.args
            and isinstance(node.args[0], ast.Name)
        ):
            name = next(k.value for k in node.keywords if k.arg == "name")
            assert isinstance(name, ast.Constant)
            groups[node.args[0].id] = (str(name.value),)
    commands: dict[tuple[str, ...], ast.FunctionDef] = {}
    for node in tree.body:
        if not isinstance(node, ast.FunctionDef):
            continue
        for decorator in node.decorator_list:
            found = _command_name(decorator, node.name)
            if found is not None and found[0] in groups:
                commands[(*groups[found[0]], found[1])] = node
    return commands


def command_imports(
    tree: ast.Module, function: ast.FunctionDef
) -> list[ast.Import | ast.ImportFrom]:
    """The imports of ``cli.py`` that running ``function`` executes: the module-level ones,
    its own, and those of the module-level functions of ``cli.py`` it calls (transitively)."""
    top_level = [n for n in tree.body if not isinstance(n, ast.FunctionDef | ast.ClassDef)]
    helpers = {n.name: n for n in tree.body if isinstance(n, ast.FunctionDef)}
    statements = list(_imports(top_level))
    seen: set[str] = set()
    todo = [function]
    while todo:
        fn = todo.pop()
        if fn.name in seen:
            continue
        seen.add(fn.name)
        statements.extend(_imports(fn.body))
        called = {
            n.func.id
            for n in ast.walk(fn)
            if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id in helpers
        }
        todo.extend(helpers[name] for name in called - seen)
    return statements


def stage_entry(cmd: str) -> Entry:
    """The entry of a stage command (see the module docstring)."""
    words = shlex.split(" ".join(cmd.split()))
    files: tuple[Path, ...] = ()
    if words[:2] == ["python", str(LAUNCHER)]:
        files, words = (LAUNCHER, MAIN), [PACKAGE, *words[2:]]
    if not words or words[0] != PACKAGE:
        raise AssertionError(f"{cmd!r}: neither `decamp <command>` nor `python {LAUNCHER}`")
    tree = _parse(CLI)
    commands = cli_commands(tree)
    for size in (2, 1):
        if tuple(words[1 : 1 + size]) in commands:
            return Entry((*files, CLI), tuple(words[1 : 1 + size]))
    raise AssertionError(f"{cmd!r}: no such decamp command in {CLI}")


def stage_code(cmd: str) -> set[Path]:
    """Every file of the repository that a stage's command runs (see the module docstring)."""
    entry = stage_entry(cmd)
    tree = _parse(CLI)
    function = cli_commands(tree)[entry.command]
    modules = imported_modules(command_imports(tree, function), CLI)
    return {*entry.files, *import_closure(modules)}


def stages() -> dict[str, dict]:
    """Stage name -> its definition (a ``foreach``'s ``do`` body; a ``matrix`` stage as is)."""
    raw = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    return {name: body.get("do", body) for name, body in raw.items()}


def code_deps(stage: dict) -> list[str]:
    return [d for d in stage.get("deps", []) if isinstance(d, str) and d.startswith(CODE_ROOTS)]


def covered(path: Path, deps: Iterable[str]) -> bool:
    """Whether a dep is the file or a folder holding it."""
    text = path.as_posix()
    return any(text == d.rstrip("/") or text.startswith(d.rstrip("/") + "/") for d in deps)


def uncovered(stage: dict) -> list[str]:
    deps = code_deps(stage)
    return sorted(p.as_posix() for p in stage_code(stage["cmd"]) if not covered(p, deps))


STAGE = re.compile(r"^  ([A-Za-z0-9_-]+):\s*$")
CODE_DEP = re.compile(r"^(\s+)- (\S+)\s*$")


def _is_code_dep(line: str) -> bool:
    return bool((dep := CODE_DEP.match(line)) and dep[2].startswith(CODE_ROOTS))


def rewrite(text: str) -> str:
    """``dvc.yaml``'s text with each stage's code-dep lines replaced by its sorted file set."""
    wanted = {n: sorted(p.as_posix() for p in stage_code(s["cmd"])) for n, s in stages().items()}
    out: list[str] = []
    stage: str | None = None
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if match := STAGE.match(line):
            stage = match[1]
        dep = CODE_DEP.match(line)
        if stage in wanted and dep and dep[2].startswith(CODE_ROOTS):
            indent = dep[1]
            while i < len(lines) and _is_code_dep(lines[i]):
                i += 1
            out += [f"{indent}- {path}" for path in wanted[stage]]
            continue
        out.append(line)
        i += 1
    return "\n".join(out) + "\n"


def main(argv: list[str]) -> int:
    path = REPO / "dvc.yaml"
    old = path.read_text()
    new = rewrite(old)
    if "--check" in argv:
        return int(new != old)
    if new != old:
        path.write_text(new)
        print("dvc.yaml: code deps rewritten")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
