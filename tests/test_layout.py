"""The package's layout rules (docs/architecture.md, issue 23), checked on the source with ``ast``.

- no library file over 800 lines;
- no module imports another module's private (``_x``) name, nor a private module of another subpackage;
- no import cycle between modules, imports inside functions included;
- the core (everything but ``cli/`` and ``viz.py``) imports neither TensorBoard, matplotlib nor tqdm;
- ``network/`` imports nothing else of the package; ``plants/`` knows no network, learner or controller.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "afnc_torch"
MAX_LINES = 800


def _modname(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _is_module(dotted: str) -> bool:
    p = PKG.parent / dotted.replace(".", "/")
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def _imports(path: Path):
    """(line, target module, imported name or None) for every ``from``/``import`` of the package."""
    mod = _modname(path)
    is_pkg = path.name == "__init__.py"
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != PKG.name:
                continue
            for alias in node.names:
                full = f"{target}.{alias.name}"
                if _is_module(full):
                    yield node.lineno, full, None
                else:
                    yield node.lineno, target, alias.name
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == PKG.name:
                    yield node.lineno, alias.name, None


def _external(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and not node.level and node.module:
            yield node.module.split(".")[0]
        elif isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name.split(".")[0]


FILES = sorted(PKG.rglob("*.py"))


def _private_parts(dotted: str) -> list[str]:
    return [p for p in dotted.split(".")[1:] if p.startswith("_") and not p.startswith("__")]


def test_the_rule_checks_see_the_package():
    assert len(FILES) > 40 and any(f.name == "gfnn.py" for f in FILES)


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(PKG)))
def test_no_library_file_over_800_lines(path):
    n = len(path.read_text().splitlines())
    assert n <= MAX_LINES, f"{path.relative_to(PKG.parent)}: {n} lines (split it: docs/architecture.md)"


def test_no_module_imports_another_modules_private_name():
    bad = []
    for path in FILES:
        mod = _modname(path)
        for line, target, name in _imports(path):
            if name is not None and name.startswith("_") and not name.startswith("__") and target != mod:
                bad.append(f"{mod}:{line} imports {target}.{name}")
            private = _private_parts(target)
            if private and target != "afnc_torch._version":
                # a private module may be imported only from inside its own (sub)package
                owner = target.rsplit(".", 1)[0]
                if not (mod == owner or mod.startswith(owner + ".")):
                    bad.append(f"{mod}:{line} imports private module {target}")
    assert not bad, "\n".join(bad)


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for path in FILES:
        mod = _modname(path)
        graph.setdefault(mod, set())
        for _, target, _name in _imports(path):
            if target != mod:
                graph[mod].add(target)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in list(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycles_even_inside_functions():
    # A package's __init__ re-exporting its modules is an edge package -> module; a module importing
    # from its own package's __init__ would close a cycle, so modules import from sibling modules or
    # from other subpackages (whose __init__ does not import back).
    cycles = _cycles(_graph())
    assert not cycles, cycles


def test_network_imports_nothing_else_of_the_package():
    bad = [(_modname(p), t) for p in FILES if _modname(p).startswith("afnc_torch.network")
           for _, t, _n in _imports(p) if not t.startswith("afnc_torch.network")]
    assert not bad, bad


def test_plants_know_no_network_learner_or_controller():
    forbidden = ("afnc_torch.network", "afnc_torch.learning", "afnc_torch.adaptive", "afnc_torch.control",
                 "afnc_torch.sim", "afnc_torch.studies", "afnc_torch.offline")
    bad = [(_modname(p), t) for p in FILES if _modname(p).startswith("afnc_torch.plants")
           for _, t, _n in _imports(p) if t.startswith(forbidden)]
    assert not bad, bad


def test_the_core_imports_no_logging_or_plotting_library():
    core = [p for p in FILES if "cli" not in p.relative_to(PKG).parts and p.name != "viz.py"]
    bad = [(str(p.relative_to(PKG)), m) for p in core for m in _external(p)
           if m in ("tensorboard", "matplotlib", "tqdm")]
    assert not bad, bad


def test_version_comes_from_its_own_module():
    from afnc_torch import __version__
    from afnc_torch._version import __version__ as v

    assert __version__ == v
    bad = [(_modname(p), line) for p in FILES for line, t, n in _imports(p)
           if n == "__version__" and t != "afnc_torch._version"]
    assert not bad, bad


def _dotted_references() -> dict[str, set[str]]:
    import re

    root = PKG.parent
    aliases = {PKG / f"{old}.py" for old in ALIASES}  # (they name their old path on purpose)
    files = [*(f for f in FILES if f not in aliases), *sorted((root / "docs").glob("*.md")),
             root / "README.md", root / "benchmarks" / "README.md"]
    refs: dict[str, set[str]] = {}
    for path in files:
        for m in re.finditer(r"\bafnc_torch(?:\.[A-Za-z_]\w*)+", path.read_text()):
            refs.setdefault(m.group(0), set()).add(str(path.relative_to(root)))
    return refs


def _stale(ref: str) -> str | None:
    """Why ``ref`` (``afnc_torch.a.b.Name``) does not name what it says, or None."""
    import importlib

    parts = ref.split(".")
    for i in range(1, len(parts) + 1):  # (a name that is a deprecated alias: stale, and never imported)
        if ".".join(parts[:i]) in {f"afnc_torch.{old}" for old in ALIASES}:
            return f"names the deprecated alias {'.'.join(parts[:i])}"
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
            break
        except ImportError:
            continue
    container = obj
    for name in parts[i:]:
        if not hasattr(obj, name):
            return f"{'.'.join(parts[:i])} has no {'.'.join(parts[i:])}"
        container, obj = obj, getattr(obj, name)
    home = getattr(obj, "__module__", None)
    if (len(parts) - i == 1 and not hasattr(container, "__path__")
            and (isinstance(obj, type) or callable(obj))
            and home and home.startswith("afnc_torch") and home != container.__name__):
        return f"defined in {home}"  # a module that only imports it (name the package or the home)
    return None


def test_the_reference_check_catches_a_moved_name():
    assert _stale("afnc_torch.network.GFNN") is None and _stale("afnc_torch.network.gfnn.GFNN") is None
    assert _stale("afnc_torch.control.afnc.Controller") == "defined in afnc_torch.control.base"
    assert "has no" in _stale("afnc_torch.gfnn_old.GFNN")
    assert "deprecated alias" in _stale("afnc_torch.gfnn.GFNN")


def test_every_dotted_name_in_the_docs_and_docstrings_resolves():
    bad = [f"{ref} ({', '.join(sorted(where))}): {why}" for ref, where in sorted(_dotted_references().items())
           if (why := _stale(ref)) is not None]
    assert not bad, "\n".join(bad)


#: the flat layout's module paths kept as deprecated aliases (issue 23), and where each moved
ALIASES = {"gfnn": "network.gfnn", "lyapunov": "adaptive.lyapunov", "experiment": "sim.experiment",
           "evaluate": "sim.evaluate", "refinement": "offline.refinement", "datasets": "offline.datasets",
           "tasks": "studies.tasks", "tune": "studies.tune", "cluster": "studies.cluster"}


@pytest.mark.parametrize("old", sorted(ALIASES))
def test_an_old_module_path_still_imports_with_a_deprecation_warning(old):
    import importlib
    import sys

    new = importlib.import_module(f"afnc_torch.{ALIASES[old]}")
    sys.modules.pop(f"afnc_torch.{old}", None)
    with pytest.warns(DeprecationWarning, match=f"afnc_torch.{old} moved to afnc_torch.{ALIASES[old]}"):
        alias = importlib.import_module(f"afnc_torch.{old}")
    assert alias.__all__ == new.__all__ and len(new.__all__) > 0
    assert all(getattr(alias, name) is getattr(new, name) for name in new.__all__)


def test_the_library_never_imports_a_deprecated_alias():
    aliases = {f"afnc_torch.{old}" for old in ALIASES}
    bad = [(_modname(p), line, t) for p in FILES if _modname(p) not in aliases
           for line, t, _n in _imports(p) if t in aliases]
    assert not bad, bad
