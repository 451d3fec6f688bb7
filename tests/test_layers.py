"""Architecture: spf_core is pure algorithm; importing all of it loads no transport or recording code. And no
module, class or function of services/ or spf_core/ outgrows the size limits that keep each readable whole, and no
line of a .py file of the repository is over 120 characters (ruff's E501)."""
import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("services", "spf_core")
MAX_MODULE_LINES, MAX_CLASS_LINES, MAX_FUNCTION_LINES = 500, 200, 40
TYPER_DECLARATIONS = ("Option", "Argument")


def test_spf_core_imports_no_zenoh_mcap_or_services():
    code = ("import pkgutil, sys, importlib, spf_core\n"
            "for m in pkgutil.iter_modules(spf_core.__path__): importlib.import_module('spf_core.' + m.name)\n"
            "print(sorted(n for n in sys.modules if n.split('.')[0] in ('zenoh', 'mcap', 'services', 'msgpack')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def is_typer_declaration(node: ast.expr) -> bool:
    """``typer.Option(...)`` or ``typer.Argument(...)``."""
    return (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in TYPER_DECLARATIONS
            and isinstance(node.func.value, ast.Name) and node.func.value.id == "typer")


def shared_typer_declarations(trees: dict[Path, ast.Module]) -> set[str]:
    """Module-level names bound to a typer declaration (services/cli/options.py's ``EnvOpt`` ...)."""
    return {target.id for tree in trees.values() for node in tree.body
            if isinstance(node, ast.Assign) and is_typer_declaration(node.value)
            for target in node.targets if isinstance(target, ast.Name)}


def is_typer_command(fn: ast.FunctionDef | ast.AsyncFunctionDef, shared: set[str]) -> bool:
    """A CLI command: a parameter's default is a typer declaration, written out or a shared one by name."""
    defaults = [*fn.args.defaults, *(d for d in fn.args.kw_defaults if d is not None)]
    return any(is_typer_declaration(d) or (isinstance(d, ast.Name) and d.id in shared) for d in defaults)


def function_lines(fn: ast.FunctionDef | ast.AsyncFunctionDef, shared: set[str]) -> int:
    """A function's length from its ``def``; a typer command's from its first body statement (the docstring),
    since its signature is the command's declaration of flags and help, not logic."""
    first = fn.body[0].lineno if is_typer_command(fn, shared) else fn.lineno
    return fn.end_lineno - first + 1


def size_offenders(trees: dict[Path, ast.Module]) -> list[str]:
    """Every module, class and function over its limit, as ``path:line name: N lines (limit M)``."""
    shared = shared_typer_declarations(trees)
    offenders = []
    for path, tree in sorted(trees.items()):
        name = path.relative_to(ROOT).as_posix()
        lines = len(path.read_text().splitlines())
        if lines > MAX_MODULE_LINES:
            offenders.append(f"{name}: module, {lines} lines (limit {MAX_MODULE_LINES})")
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef) and node.end_lineno - node.lineno + 1 > MAX_CLASS_LINES:
                offenders.append(f"{name}:{node.lineno} class {node.name}: {node.end_lineno - node.lineno + 1} lines "
                                 f"(limit {MAX_CLASS_LINES})")
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = function_lines(node, shared)
                if length > MAX_FUNCTION_LINES:
                    kind = "typer command body" if is_typer_command(node, shared) else "function"
                    offenders.append(f"{name}:{node.lineno} {kind} {node.name}: {length} lines "
                                     f"(limit {MAX_FUNCTION_LINES})")
    return offenders


def test_no_module_class_or_function_of_services_or_spf_core_is_over_its_size_limit():
    """At most 500 lines a module, 200 a class, 40 a function, counted from its ``def`` line to its last line.
    A typer command (a parameter's default is ``typer.Option``/``typer.Argument``) is measured by its body,
    from its first statement (the docstring) to the end: its signature declares the CLI's flags and help."""
    trees = {path: ast.parse(path.read_text(), str(path)) for package in PACKAGES
             for path in (ROOT / package).rglob("*.py")}
    assert len(trees) > 50  # the packages were found
    offenders = size_offenders(trees)
    assert not offenders, "over the size limits (split into well-named pieces):\n" + "\n".join(offenders)


def test_no_line_of_a_python_file_of_the_repository_is_over_120_characters():
    """Every .py file of the repository, by ruff's E501 with pyproject.toml's [tool.ruff] (line-length 120, that
    rule alone): the size limits above are not to be met by longer lines. Wrap an offending line by hand."""
    command = [sys.executable, "-m", "ruff", "check", "--no-cache", "--select", "E501",
               "--output-format", "concise", "."]
    out = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, "lines over 120 characters:\n" + out.stdout + out.stderr


pytestmark = pytest.mark.quick  # sub-second unit tests: bash scripts/test.sh -m quick


def module_imports(path: Path) -> set[str]:
    """The project modules a file imports at the top of the module or under TYPE_CHECKING (function-level imports
    are deferred on purpose and left out)."""
    name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
    package = name.rsplit(".", 1)[0] if path.name != "__init__.py" else name
    found = set()
    body = ast.parse(path.read_text()).body
    nodes = [*body, *(n for node in body if isinstance(node, ast.If) for n in node.body)]
    for node in nodes:
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{parent}.{base}" if base else parent
            found |= {base} | {f"{base}.{a.name}" for a in node.names}
    return {m for m in found if m.split(".")[0] in PACKAGES}


def import_cycle(graph: dict[str, set[str]]) -> list[str]:
    """One cycle of the graph as a path (empty without one)."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str]:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        state[node] = 2
        stack.pop()
        return []

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return []


def test_no_two_modules_import_each_other_even_for_types_only():
    files = {".".join(p.relative_to(ROOT).with_suffix("").parts): p for pkg in PACKAGES
             for p in (ROOT / pkg).rglob("*.py") if p.name != "__init__.py"}
    graph = {name: {m for m in module_imports(path) if m in files and m != name} for name, path in files.items()}
    assert not import_cycle(graph), " -> ".join(import_cycle(graph))
    assert import_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
