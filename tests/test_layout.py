"""The layout's rules (docs/design.md, "Layout"): no import cycle, small packages, small modules, old names kept.

Imports are read from the source with ``ast``, function-level ones included, so a cycle that only a
late import hides is found too. An edge goes to the module an import names (``from a.b import c`` to
``a.b.c`` where that is a module, else to the package ``a.b``); a package's ``__init__`` is the node of
the package itself.
"""

from __future__ import annotations

import ast
import importlib
import sys
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = {
    "bandprec": ROOT / "src" / "bandprec",
    "bandprec_catching": ROOT / "plugins" / "catching" / "src" / "bandprec_catching",
    "bandprec_reaching": ROOT / "plugins" / "reaching" / "src" / "bandprec_reaching",
    "bandprec_via_point": ROOT / "plugins" / "via_point" / "src" / "bandprec_via_point",
}
MAX_MODULES_PER_PACKAGE = 12
MAX_LINES_PER_MODULE = 400


def _modules() -> dict[str, Path]:
    out = {}
    for top, folder in SOURCES.items():
        for path in folder.rglob("*.py"):
            parts = [top, *path.relative_to(folder).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _is_package(name: str, modules: dict[str, Path]) -> bool:
    return modules[name].name == "__init__.py"


def _edges(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules that ``name`` imports anywhere in its body."""
    package = name if _is_package(name, modules) else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name in modules}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join([*base, *([node.module] if node.module else [])])
            else:
                target = node.module or ""
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                if sub in modules:
                    out.add(sub)
                elif target in modules:
                    out.add(target)
    out.discard(name)
    return out


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph``, or None (iterative depth-first search)."""
    state: dict[str, int] = {}
    for start in sorted(graph):
        if state.get(start):
            continue
        stack = [(start, iter(sorted(graph[start])))]
        path = [start]
        state[start] = 1
        while stack:
            node, children = stack[-1]
            child = next(children, None)
            if child is None:
                stack.pop()
                path.pop()
                state[node] = 2
            elif state.get(child) == 1:
                return path[path.index(child) :] + [child]
            elif not state.get(child):
                state[child] = 1
                path.append(child)
                stack.append((child, iter(sorted(graph.get(child, ())))))
    return None


def test_cycle_finder_finds_a_planted_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycle_even_through_function_level_imports():
    modules = _modules()
    graph = {name: _edges(name, path, modules) for name, path in modules.items()}
    assert _cycle(graph) is None


def test_the_library_never_imports_a_plugin():
    modules = _modules()
    for name, path in modules.items():
        if name.split(".")[0] == "bandprec":
            plugins = {m for m in _edges(name, path, modules) if not m.startswith("bandprec.") and m != "bandprec"}
            assert not plugins, f"{name} imports {plugins}"


def test_no_package_holds_more_than_twelve_modules():
    counts: dict[Path, int] = {}
    for path in _modules().values():
        if path.name != "__init__.py":
            counts[path.parent] = counts.get(path.parent, 0) + 1
    big = {str(p.relative_to(ROOT)): n for p, n in counts.items() if n > MAX_MODULES_PER_PACKAGE}
    assert not big


def test_no_module_over_four_hundred_lines():
    lines = {str(p.relative_to(ROOT)): len(p.read_text().splitlines()) for p in _modules().values()}
    assert not {name: n for name, n in lines.items() if n > MAX_LINES_PER_MODULE}


@pytest.mark.parametrize("package", ["bandprec", "bandprec_catching"])
def test_old_module_names_still_import_with_a_deprecation_warning(package):
    top = importlib.import_module(package)
    for old, new in (top._compat.OLD_NAMES if package == "bandprec" else top.OLD_NAMES).items():
        sys.modules.pop(old, None)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            module = importlib.import_module(old)
        assert module is importlib.import_module(new)
        assert module.__spec__.name == new  # the alias leaves the module's own spec alone
        assert any(issubclass(w.category, DeprecationWarning) and new in str(w.message) for w in caught), old


def test_every_public_name_loads_and_nothing_else_is_public():
    """``bandprec.__all__`` and the lazily loaded homes (bandprec._api) name the same things."""
    import bandprec
    from bandprec import _api

    assert all(hasattr(bandprec, name) for name in bandprec.__all__)
    public = {name for name in vars(_api) if not name.startswith("_") and name != "annotations"}
    assert public == set(bandprec.__all__)


def test_the_readme_map_names_every_module():
    readme = (ROOT / "README.md").read_text()
    layout = readme[readme.index("## Layout") :]
    unnamed = [str(p.relative_to(ROOT)) for p in _modules().values() if p.name != "__init__.py" and p.name not in layout]
    assert not unnamed
