"""The layering (core/ never imports db/ or app/; db/ never imports app/; app/ reaches the database only through
db.store) and no import circles anywhere in app/, core/ and db/, with imports at the top of a module and inside
functions counted alike."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("app", "core", "db")
FORBIDDEN = {"core": ("db", "app"), "db": ("app",)}


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path, root: Path = ROOT) -> set[str]:
    """Every module `path` imports (absolute names; relative imports resolved), at any depth of the file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    here = module_name(path, root)
    package = here if path.name == "__init__.py" else here.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            out.add(base)
            out |= {f"{base}.{a.name}" for a in node.names}  # `from pkg import module` imports pkg.module
    return out


def import_graph(root: Path = ROOT, packages=PACKAGES) -> dict[str, set[str]]:
    """{module: the project's modules it imports} over the packages' .py files."""
    files = {module_name(p, root): p for pkg in packages for p in sorted((root / pkg).rglob("*.py"))}
    return {name: {m for m in imported_modules(path, root) if m in files and m != name}
            for name, path in files.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle as [a, b, ..., a], or None (depth-first search, colouring modules on the stack)."""
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_layering(package):
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        hits = {m.split(".")[0] for m in imported_modules(path)} & set(FORBIDDEN[package])
        if hits:
            bad.append(f"{path.relative_to(ROOT)} imports {sorted(hits)}")
    assert not bad, "\n".join(bad)


def test_the_store_is_the_only_way_into_the_database():
    """app/ reaches the database through db.store alone: no SQLAlchemy, no ORM models (their queries live in the
    store's areas)."""
    bad = []
    for path in sorted((ROOT / "app").rglob("*.py")):
        hits = sorted(m for m in imported_modules(path) if m.split(".")[0] == "sqlalchemy"
                      or m == "db.models" or m.startswith("db.models."))
        if hits:
            bad.append(f"{path.relative_to(ROOT)} imports {hits}")
    assert not bad, "\n".join(bad)


def test_the_product_imports_no_test_or_benchmark_code():
    """Fixtures and benchmarks stay out of app/, core/ and db/ (the UI's sample store lives in tests/)."""
    bad = [f"{p.relative_to(ROOT)} imports {sorted(h)}" for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))
           if (h := {m for m in imported_modules(p) if m.split(".")[0] in ("tests", "bench")})]
    assert not bad, "\n".join(bad)


def test_no_module_imports_another_modules_private_name():
    """A name another module uses is public inside its package: `from core.x import _y` is refused."""
    bad = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
                if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] in PACKAGES:
                    bad += [f"{path.relative_to(ROOT)}: {node.module}.{a.name}" for a in node.names
                            if a.name.startswith("_") and not a.name.startswith("__")]
    assert not bad, "\n".join(bad)


def test_no_import_circles():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import circle: " + " -> ".join(cycle)


def test_the_loop_never_imports_the_commands():
    graph = import_graph()
    bad = sorted(f"{m} imports {sorted(d for d in deps if d.startswith('app.commands'))}"
                 for m, deps in graph.items() if m.startswith("app.loop")
                 and any(d.startswith("app.commands") for d in deps))
    assert not bad, "\n".join(bad)


def test_a_command_imports_no_other_command():
    """Commands share only app.commands.common (flag types, --db, progress); what two commands both need lives in
    the loop, the UI or core."""
    graph = import_graph()
    shared = {"app.commands", "app.commands.common"}
    bad = sorted(f"{m} imports {sorted(d for d in deps if d.startswith('app.commands.') and d not in shared)}"
                 for m, deps in graph.items() if m.startswith("app.commands.") and m not in shared
                 and any(d.startswith("app.commands.") and d not in shared for d in deps))
    assert not bad, "\n".join(bad)


def test_the_checks_see_circles_and_forbidden_imports(tmp_path):
    """The graph and the circle search on a small tree: a function-level import closes a circle, a relative import
    counts, and a core module importing db is seen."""
    (tmp_path / "core").mkdir()
    (tmp_path / "core" / "__init__.py").write_text("")
    (tmp_path / "core" / "a.py").write_text("from core.b import f\n")
    (tmp_path / "core" / "b.py").write_text("def f():\n    from . import c\n")
    (tmp_path / "core" / "c.py").write_text("import core.a\nfrom db.store import Store\n")
    (tmp_path / "core" / "d.py").write_text("from core import a\n")
    graph = import_graph(tmp_path, ("core",))
    assert graph["core.b"] == {"core", "core.c"} and "core.a" in graph["core.d"]  # the package, then its module
    assert find_cycle(graph) == ["core.a", "core.b", "core.c", "core.a"]
    assert "db.store" in imported_modules(tmp_path / "core" / "c.py", tmp_path)
    (tmp_path / "core" / "c.py").write_text("import core.d\n")  # core.d -> core.a -> core.b -> core.c -> core.d
    assert find_cycle(import_graph(tmp_path, ("core",))) == ["core.a", "core.b", "core.c", "core.d", "core.a"]
    (tmp_path / "core" / "c.py").write_text("")
    assert find_cycle(import_graph(tmp_path, ("core",))) is None
