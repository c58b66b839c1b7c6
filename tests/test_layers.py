"""Architecture checks: every module imports only downward, there are no import cycles, the model layer never
imports polars / pyarrow, every package is in pyproject.toml, and the built wheel installs only `xtrack`.

Layers, bottom to top: xtrack.model (tensors, config dataclasses, physical constants) <- xtrack.pipeline
(stages over artifacts) <- xtrack.viz (reads artifacts) <- xtrack.orchestrate (run, demo, crossval) and
the package root's lazy Python API <- xtrack.cli. Imports inside functions count too: a lazy import is
still a dependency.
"""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import tomllib

REPO = Path(__file__).resolve().parents[1]
#: top-level folder -> installed package name
FOLDERS = {"model": "xtrack.model", "pipeline": "xtrack.pipeline", "viz": "xtrack.viz", "cli": "xtrack.cli",
           "xtrack": "xtrack"}
#: layer rank of a module by its package prefix (longest prefix wins)
RANKS = {"xtrack.model": 0, "xtrack.pipeline": 1, "xtrack.viz": 2, "xtrack.orchestrate": 3, "xtrack": 3,
         "xtrack.cli": 4}
BARE = {"model", "pipeline", "viz", "cli"}


def _modules() -> dict[str, Path]:
    mods = {}
    for folder, pkg in FOLDERS.items():
        root = REPO / folder
        for p in sorted(root.rglob("*.py")):
            rel = p.relative_to(root).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join([pkg, *parts])] = p
    return mods


MODULES = _modules()


def _rank(mod: str) -> int:
    best = max((p for p in RANKS if mod == p or mod.startswith(p + ".")), key=len)
    return RANKS[best]


def _imports(path: Path) -> list[tuple[str, int]]:
    """(imported name, line) of every import in the file, at any depth (relative imports resolved)."""
    tree = ast.parse(path.read_text(), str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module is not None and node.level == 0:
            out.append((node.module, node.lineno))
            out += [(f"{node.module}.{a.name}", node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level:
            raise AssertionError(f"{path}:{node.lineno}: relative import; use absolute xtrack.* imports")
    return out


def _edges() -> dict[str, set[str]]:
    """module -> the xtrack modules it imports (``from a.b import c`` counts a.b.c when c is a module)."""
    graph = {}
    for mod, path in MODULES.items():
        deps = set()
        for name, _ in _imports(path):
            if name in MODULES:
                deps.add(name)
            elif name.rsplit(".", 1)[0] in MODULES and name.startswith("xtrack"):
                deps.add(name.rsplit(".", 1)[0])
        deps.discard(mod)
        graph[mod] = deps
    return graph


def test_no_bare_top_level_imports():
    bad = [f"{p.relative_to(REPO)}:{line}: import {name}" for m, p in MODULES.items() for name, line in _imports(p)
           if name.split(".")[0] in BARE]
    assert not bad, "\n".join(bad)


def test_every_import_goes_downward():
    bad = []
    for mod, deps in _edges().items():
        for d in deps:
            # a package's __init__ may import its own submodules, and a module its package: same layer
            if _rank(d) > _rank(mod):
                bad.append(f"{mod} (layer {_rank(mod)}) imports {d} (layer {_rank(d)})")
    assert not bad, "\n".join(sorted(bad))


def test_no_import_cycles():
    graph = _edges()
    # package __init__ modules are entered whenever a submodule is imported; an edge from a package to
    # its own submodule is the normal re-export, not a cycle, so only module -> module edges are kept
    index, low, stack, on, sccs = {}, {}, [], set(), []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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
                sccs.append(sorted(comp))

    sys.setrecursionlimit(10_000)
    for v in graph:
        if v not in index:
            visit(v)
    assert not sccs, f"import cycles: {sccs}"


def test_model_layer_is_tensor_only():
    """xtrack.model sees tensors and config dataclasses: no polars / pyarrow, no pipeline."""
    bad = [f"{p.relative_to(REPO)}:{line}: {name}" for m, p in MODULES.items() if _rank(m) == 0
           for name, line in _imports(p) if name.split(".")[0] in ("polars", "pyarrow")]
    assert not bad, "\n".join(bad)


def test_every_package_is_listed_in_pyproject():
    cfg = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(cfg["packages"])
    found = {m for m, p in MODULES.items() if p.name == "__init__.py"}
    assert found == listed, f"missing: {sorted(found - listed)}, stale: {sorted(listed - found)}"
    for pkg, folder in cfg["package-dir"].items():
        assert FOLDERS[folder] == pkg


def test_model_import_does_not_load_polars():
    code = ("import sys, xtrack.model.registry as r, xtrack.model.metrics, xtrack.model.training; "
            "[r.build_model(r.preset(n)) for n in r.preset_names()]; "
            "print('polars' in sys.modules, 'pyarrow' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_wheel_installs_only_the_xtrack_import_name(tmp_path):
    # build from a copy: setuptools writes build/ and *.egg-info into the source tree it builds
    src = tmp_path / "src"
    for item in (*FOLDERS, "pyproject.toml", "README.md"):
        p = REPO / item
        if p.is_dir():
            shutil.copytree(p, src / item, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        else:
            shutil.copy2(p, src / item)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                        "-w", str(tmp_path), str(src)], capture_output=True, text=True)
    if r.returncode != 0 and "No module named" in r.stderr:
        pytest.skip(f"cannot build a wheel here: {r.stderr.strip().splitlines()[-1]}")
    assert r.returncode == 0, r.stderr
    (wheel,) = tmp_path.glob("xtrack-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith((".dist-info", ".data"))}
    assert top == {"xtrack"}, top
    # every subpackage made it in, the CLI entry point included
    for pkg in ("xtrack/model/xnet.py", "xtrack/pipeline/schema.py", "xtrack/viz/", "xtrack/cli/main.py",
                "xtrack/orchestrate/run.py"):
        assert any(n.startswith(pkg) for n in names), pkg
    ep = next(n for n in names if n.endswith("entry_points.txt"))
    assert "xtrack = xtrack.cli.main:app" in zipfile.ZipFile(wheel).read(ep).decode()


def test_cli_start_up_does_not_import_torch():
    # every stage runs as its own `xtrack` process: torch at start-up cost each data stage (ingest, derive,
    # balance, window: no model) about 4 CPU s, more than most of their work on a recording; the commands
    # that need it import it when they run
    code = "import sys, xtrack.cli.main; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False"]


#: issue 24's target: a module a reader can hold in their head (the production folders; tests, bench and docs
#: scripts are not held to it)
MAX_MODULE_LINES = 400


def test_no_production_module_is_over_400_lines():
    long = {str(p.relative_to(REPO)): n for p in MODULES.values()
            if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES}
    assert not long, long
