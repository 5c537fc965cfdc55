"""The package's layering, read from the source with `ast` (nothing is imported): no import cycle, no
import up the pipeline (LAYERS), every name imported from the module that defines it, no unused (re-
exported) pram import, one machine line for the benchmarks.

Every `import` / `from ... import` statement of a module under src/pram counts, at module level and
inside functions alike (a function-level import is still a dependency; it only runs later). An import
of `pram.a.b` is an edge to the module `pram.a.b` and to every package above it that the importer is not
inside (`pram.a`: its __init__ runs first). A name imported from a package that is not one of its
modules (`from pram.a import X`) is an edge to the package `pram.a`. Compiled extensions are leaves.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PKG = SRC / "pram"

# The pipeline, lowest first: a module may import its own layer and the layers below, never one above
# (the longest prefix names a module's layer; "pram" is the package's own __init__ only).
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("base", ("pram", "pram.config", "pram.geometry", "pram.io_utils", "pram.memory", "pram.validation", "pram.work",
              "pram.posefile", "pram.engine")),
    ("data", ("pram.datasets",)),
    ("features", ("pram.features", "pram.retrieval")),
    ("mapping", ("pram.mapping",)),
    ("landmarks", ("pram.landmarks", "pram.mapfile", "pram.quantization")),
    ("recognition", ("pram.recognition",)),
    ("localization", ("pram.localization", "pram.baseline")),
    ("evaluation", ("pram.evaluation", "pram.report")),
    ("jobs", ("pram.pipeline", "pram.update", "pram.baseline.run", "pram.demo")),
    ("top", ("pram.service", "pram.client", "pram.cli", "pram.__main__")),
]


def _module_name(path: Path) -> tuple[str, bool]:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    is_package = parts[-1] == "__init__"
    if is_package:
        parts = parts[:-1]
    return ".".join(parts), is_package


def modules() -> dict[str, tuple[Path | None, bool]]:
    """Module name -> (source file, is a package); compiled extensions (built or not) have no source."""
    out: dict[str, tuple[Path | None, bool]] = {}
    for p in sorted(PKG.rglob("*.py")):
        name, is_package = _module_name(p)
        out[name] = (p, is_package)
    for p in sorted(PKG.rglob("*.c")):
        name, _ = _module_name(p)
        out.setdefault(name, (None, False))
    return out


def _targets(mod: str, is_package: bool, node: ast.Import | ast.ImportFrom, known: set[str]) -> list[str]:
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        if node.level:
            base = mod.split(".") if is_package else mod.split(".")[:-1]
            base = base[:len(base) - (node.level - 1)]
            pkg = ".".join(base + ([node.module] if node.module else []))
        else:
            pkg = node.module or ""
        names = [f"{pkg}.{a.name}" if f"{pkg}.{a.name}" in known else pkg for a in node.names]
    out = []
    for name in names:
        if name.split(".")[0] != "pram":
            continue
        while name not in known:  # `import pram.a.b as c` of a name that is no module: its package
            name = name.rsplit(".", 1)[0]
        # the packages above it run first, unless the importer is inside them already
        parents = [".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 1)]
        out += [p for p in parents if not (mod == p or mod.startswith(p + "."))] + [name]
    return out


def import_graph() -> dict[str, dict[str, int]]:
    """module -> {imported pram module: line of the first import}."""
    mods = modules()
    known = set(mods)
    graph: dict[str, dict[str, int]] = {m: {} for m in mods}
    for mod, (path, is_package) in mods.items():
        if path is None:
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                for t in _targets(mod, is_package, node, known):
                    if t != mod:
                        graph[mod].setdefault(t, node.lineno)
    return graph


def find_cycle(graph: dict[str, dict[str, int]]) -> list[str] | None:
    """One import cycle (a list of modules, the first repeated at the end), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(v: str) -> list[str] | None:
        state[v] = 1
        path.append(v)
        for w in sorted(graph.get(v, {})):
            if state.get(w) == 1:
                return path[path.index(w):] + [w]
            if w not in state:
                found = visit(w)
                if found:
                    return found
        path.pop()
        state[v] = 2
        return None

    for v in sorted(graph):
        if v not in state:
            found = visit(v)
            if found:
                return found
    return None


def layer_of(mod: str) -> int:
    best, rank = -1, None
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (mod == p or (p != "pram" and mod.startswith(p + "."))) and len(p) > best:
                best, rank = len(p), i
    if rank is None:
        raise AssertionError(f"{mod} is in no layer of tests/test_structure.py's LAYERS: place it there")
    return rank


def upward_imports(graph: dict[str, dict[str, int]]) -> list[tuple[str, str, int]]:
    return [(m, t, line) for m, ts in graph.items() for t, line in ts.items() if layer_of(t) > layer_of(m)]


# the checks themselves, on small graphs ------------------------------------------------------
def test_find_cycle_on_small_graphs():
    assert find_cycle({"a": {"b": 1}, "b": {"c": 1}, "c": {}}) is None
    assert find_cycle({"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b": 1, "c": 1}, "b": {"c": 1}, "c": {}, "d": {"d2": 1}, "d2": {"d": 1}}) \
        == ["d", "d2", "d"]


def test_import_resolution():
    known = {"pram", "pram.a", "pram.a.b", "pram.a.c", "pram.x"}
    stmt = ast.parse("from .b import f\nfrom . import c\nfrom .. import PramError\nfrom ..x import y\n"
                     "import pram.a.b\nimport numpy\nfrom pram.a import Thing\n").body
    got = [_targets("pram.a.c", False, s, known) for s in stmt]
    assert got == [["pram.a.b"], ["pram.a.c"], ["pram"], ["pram.x"], ["pram.a.b"], [], ["pram.a"]]
    # from outside pram.a, pram.a's __init__ runs before pram.a.b
    assert _targets("pram.x", False, ast.parse("from .a.b import f").body[0], known) == ["pram.a", "pram.a.b"]


def test_graph_sees_function_level_imports():
    graph = import_graph()
    # pram.cli imports the jobs inside its commands only
    assert "pram.pipeline" in graph["pram.cli"] and "pram.work" in graph["pram.cli"]
    # pram.pipeline imports the landmark map's builder inside map_datasets only
    assert "pram.landmarks.build" in graph["pram.pipeline"]
    assert "pram.localization._radius_search" in graph["pram.localization.radius_search"]


# the package -----------------------------------------------------------------------------------
def test_no_import_cycle():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_no_upward_import():
    bad = upward_imports(import_graph())
    assert not bad, "imports up the pipeline (layers in tests/test_structure.py):\n" + "\n".join(
        f"  {m} (line {line}) imports {t}" for m, t, line in bad)


@pytest.mark.parametrize("low, high", [
    ("pram.mapping", "pram.baseline"),      # map building uses pram.retrieval, not the HM's package
    ("pram.mapping", "pram.pipeline"),
    ("pram.mapping", "pram.landmarks"),
    ("pram.retrieval", "pram.baseline"),
    ("pram.localization", "pram.datasets"),  # ground truth never reaches the localizer
    ("pram.localization", "pram.evaluation"),
    ("pram.recognition", "pram.localization"),
    ("pram.evaluation", "pram.pipeline"),
])
def test_known_upward_imports_are_absent(low, high):
    graph = import_graph()
    bad = [(m, t) for m, ts in graph.items() if m == low or m.startswith(low + ".")
           for t in ts if t == high or t.startswith(high + ".")]
    assert not bad, f"{low} must not import {high}: {bad}"


def third_party_imports(name: str) -> dict[str, int]:
    """pram module -> line of its first import of the top-level package `name` (module or function level)."""
    out: dict[str, int] = {}
    for mod, (path, _) in modules().items():
        if path is None:
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                hit = any(a.name.split(".")[0] == name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                hit = not node.level and (node.module or "").split(".")[0] == name
            else:
                continue
            if hit:
                out.setdefault(mod, node.lineno)
    return out


def test_one_module_imports_ray():
    """Stages never know where they run: the Ray engine is the one module that imports ray, and only the
    engine chooser imports it (inside engine_for, for --engine ray)."""
    assert set(third_party_imports("ray")) == {"pram.engine.ray_engine"}
    importers = [m for m, ts in import_graph().items() if "pram.engine.ray_engine" in ts]
    assert importers == ["pram.engine.choose"]
    tree = ast.parse((PKG / "engine" / "choose.py").read_text())
    top = [n for n in tree.body if isinstance(n, ast.ImportFrom) and (n.module or "").endswith("ray_engine")]
    assert not top, "pram.engine.choose imports the Ray engine at module level"


def test_local_engine_imports_no_ray():
    """`pip install pram` runs without Ray: the CLI, the jobs and the local engine never import it."""
    import subprocess
    import sys
    code = ("import sys; import pram.cli, pram.pipeline, pram.mapping.build, pram.recognition.train, "
            "pram.localization.batch; from pram.engine.choose import engine_for; engine_for().close(); "
            "assert 'ray' not in sys.modules, 'ray imported'")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**__import__("os").environ, "PYTHONPATH": str(SRC)})
    assert r.returncode == 0, r.stderr


def defined_names(path: Path) -> set[str]:
    """Names a module defines at its top level (def, class, assignment; also under a top-level if / try /
    with), not the names it imports."""
    out: set[str] = set()

    def targets(t: ast.expr) -> None:
        if isinstance(t, ast.Name):
            out.add(t.id)
        elif isinstance(t, (ast.Tuple, ast.List)):
            for e in t.elts:
                targets(e)

    def scan(body: list[ast.stmt]) -> None:
        for node in body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                out.add(node.name)
            elif isinstance(node, ast.Assign):
                for t in node.targets:
                    targets(t)
            elif isinstance(node, (ast.AnnAssign, ast.AugAssign)):
                targets(node.target)
            elif isinstance(node, (ast.If, ast.Try, ast.With)):
                scan(node.body)
                scan(getattr(node, "orelse", []))
                scan(getattr(node, "finalbody", []))
                for h in getattr(node, "handlers", []):
                    scan(h.body)
    scan(ast.parse(path.read_text(), str(path)).body)
    return out


def third_party_names(path: Path) -> set[str]:
    """Names a module imports at its top level from outside pram (a module may wrap a library's names)."""
    out: set[str] = set()
    for node in ast.parse(path.read_text(), str(path)).body:
        if isinstance(node, ast.ImportFrom) and not node.level and (node.module or "").split(".")[0] != "pram":
            out |= {a.asname or a.name for a in node.names}
    return out


def imports_from_second_homes(files: list[Path]) -> list[str]:
    """`from pram.X import name` where pram.X neither defines `name` nor has it as a module (nor imports
    it from a library)."""
    mods = modules()
    known = set(mods)
    defined = {m: defined_names(p) | third_party_names(p) for m, (p, _) in mods.items() if p is not None}
    bad = []
    for path in files:
        mod, is_package = _module_name(path) if path.is_relative_to(PKG) else (path.stem, False)
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, ast.ImportFrom) or node.module == "__future__":
                continue
            if node.level and not path.is_relative_to(PKG):
                continue
            home = _targets(mod, is_package, ast.ImportFrom(module=node.module, names=[ast.alias("*")],
                                                            level=node.level), known)
            if not home or not home[-1].startswith("pram"):
                continue
            home = home[-1]
            for a in node.names:
                if f"{home}.{a.name}" not in known and a.name not in defined.get(home, set()):
                    bad.append(f"{path.relative_to(SRC.parent)}:{node.lineno}: {a.name} from {home}")
    return bad


def test_every_name_is_imported_from_its_home():
    """One home per public name: importers import a name from the module that defines it, so no module
    or package __init__ re-exports another's names."""
    root = SRC.parent
    files = sorted(PKG.rglob("*.py")) + sorted((root / "tests").glob("*.py")) + sorted((root / "benchmarks").glob("*.py"))
    bad = imports_from_second_homes(files)
    assert not bad, "names imported from a module that does not define them:\n" + "\n".join(bad)


def test_second_home_check_on_a_small_package(tmp_path, monkeypatch):
    pkg = tmp_path / "pram"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("class PramError(Exception):\n    pass\n")
    (pkg / "sub" / "__init__.py").write_text("from .home import thing  # a re-export\n")
    (pkg / "sub" / "home.py").write_text("from .. import PramError\n\ndef thing():\n    raise PramError\n")
    (pkg / "user.py").write_text("from .sub import thing\nfrom .sub.home import thing as t2\nfrom .sub import home\n"
                                 "USED = (thing, t2, home)\n")
    monkeypatch.setitem(globals(), "SRC", tmp_path)
    monkeypatch.setitem(globals(), "PKG", pkg)
    assert imports_from_second_homes(sorted(pkg.rglob("*.py"))) == [f"{tmp_path.name}/pram/user.py:1: thing from pram.sub"]
    assert unused_pram_imports() == ["pram.sub (line 1): thing"]


def unused_pram_imports() -> list[str]:
    """Names a module of pram imports from pram at its top level and never uses (re-exports in the
    making: `# noqa: F401` imports)."""
    mods = modules()
    known = set(mods)
    bad = []
    for mod, (path, is_package) in mods.items():
        if path is None:
            continue
        tree = ast.parse(path.read_text(), str(path))
        used = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}
        # a name in a string (a quoted annotation, __all__) counts as used
        used |= set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", " ".join(
            n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str))))
        for node in tree.body:
            if isinstance(node, ast.ImportFrom) and any(t.startswith("pram") for t in _targets(mod, is_package, node, known)):
                bad += [f"{mod} (line {node.lineno}): {a.asname or a.name}" for a in node.names
                        if (a.asname or a.name) not in used]
    return bad


def test_no_unused_pram_imports():
    bad = unused_pram_imports()
    assert not bad, "pram names imported and never used (re-exports):\n" + "\n".join(bad)


# the benchmarks -------------------------------------------------------------------------------
def test_benchmarks_share_one_machine_line():
    """One machine() (benchmarks/_common.py): no benchmark has its own copy or spells platform.machine()."""
    import os
    import sys
    bench = SRC.parent / "benchmarks"
    own, users = [], []
    for path in sorted(bench.glob("*.py")):
        if path.name == "_common.py":
            continue
        tree = ast.parse(path.read_text(), str(path))
        own += [f"{path.name}:{n.lineno}" for n in ast.walk(tree)
                if (isinstance(n, ast.FunctionDef) and n.name == "machine")
                or (isinstance(n, ast.Attribute) and n.attr == "machine" and isinstance(n.value, ast.Name)
                    and n.value.id == "platform")]
        if any(isinstance(n, ast.ImportFrom) and n.module == "_common" for n in tree.body):
            users.append(path.stem)
    assert not own, f"a machine line of its own: {own}"
    assert {"ablation", "compare", "descriptors", "faults", "latency", "tracking"} <= set(users)
    sys.path.insert(0, str(bench))
    try:
        from _common import machine
    finally:
        sys.path.remove(str(bench))
    line = machine()
    assert f"{os.cpu_count()} cores" in line and ("no GPU" in line or "CUDA" in line)
