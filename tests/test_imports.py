"""The import graph of src/clar_rl: no cycle among module-level imports, layers import downwards
only (lazy imports inside functions included), and every module imports in a fresh interpreter.

The graph is read from the source (``ast``), so it sees every module, including those no test
imports; the subprocess test checks the same thing by running the imports."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = SRC / "clar_rl"

#: The layers, lowest first: the top-level subpackages (and modules) of clar_rl in the order the data
#: flows. A layer never imports a higher one (a layer may import within itself); a new top-level
#: package or module must be placed here (test_every_top_level_entry_has_a_layer).
LAYERS = [
    "core", "storage", "ops", "envs", "models", "transforms", "policies", "rollout", "training",
    "data", "stages", "experiments",
]


def _name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _targets(node: ast.AST, here: str, is_package: bool) -> set[str]:
    """clar_rl modules an import statement loads: the imported module (``from P import sub``: the
    submodule P.sub when it is one; ``from P import name``: P itself, even from inside P, whose
    ``__init__`` may not have defined ``name`` yet) and every package above it that ``here`` is not
    inside (Python runs those packages' ``__init__`` first)."""
    names = []
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    elif isinstance(node, ast.ImportFrom):
        base = node.module or ""
        if node.level:
            pkg = here.split(".") if is_package else here.split(".")[:-1]
            base = ".".join(pkg[: len(pkg) - node.level + 1] + ([node.module] if node.module else []))
        subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in MODULES]
        names = subs if len(subs) == len(node.names) else [base, *subs]
    out = {name for name in names if name in MODULES and name not in (here, "clar_rl")}
    for name in names:
        name = name.rpartition(".")[0]
        while name in MODULES and name != "clar_rl":
            if name != here and not here.startswith(name + "."):
                out.add(name)
            name = name.rpartition(".")[0]
    return out


def _imports(module: str, top_level_only: bool) -> set[str]:
    path = MODULES[module]
    tree = ast.parse(path.read_text())
    is_package = path.name == "__init__.py"
    if not top_level_only:
        return set().union(*(_targets(n, module, is_package) for n in ast.walk(tree)))
    out, stack = set(), list(tree.body)
    while stack:  # statements that run at import: the body, and the branches of if / try at top level
        n = stack.pop()
        if isinstance(n, (ast.If, ast.Try)):
            stack += n.body + n.orelse + [s for h in getattr(n, "handlers", []) for s in h.body] + getattr(n, "finalbody", [])
        else:
            out |= _targets(n, module, is_package)
    return out


def _layer(module: str) -> int:
    top = module.split(".")[1]
    if top not in LAYERS:
        raise AssertionError(f"clar_rl.{top} has no layer: add it to LAYERS in {Path(__file__).name}")
    return LAYERS.index(top)


def test_the_graph_reader_sees_known_imports():
    """The reader is not vacuous: known module-level and lazy imports are found."""
    assert "clar_rl.training" in _imports("clar_rl.stages.pretrain._run", top_level_only=True)
    assert "clar_rl.models" in _imports("clar_rl.stages.pretrain._run", top_level_only=False)  # inside build_model
    assert "clar_rl.models" not in _imports("clar_rl.stages.pretrain._run", top_level_only=True)
    assert "clar_rl.models.teachers" in _imports("clar_rl.models._pretrain_objective", top_level_only=True)
    assert "clar_rl.envs.warp" in _imports("clar_rl.envs.backend", top_level_only=False)  # inside Backend.parse
    assert "clar_rl.envs.warp" not in _imports("clar_rl.envs.backend", top_level_only=True)


def test_no_import_cycle_at_module_level():
    graph = {m: _imports(m, top_level_only=True) for m in MODULES}
    state: dict[str, int] = {}
    cycles = []

    def visit(m: str, path: list[str]) -> None:  # path: the modules being imported, m last
        state[m] = 1
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                cycles.append(" -> ".join(path[path.index(t):] + [t]))
            elif t not in state:
                visit(t, path + [t])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, "module-level import cycles:\n" + "\n".join(cycles)


def test_layers_import_downwards_only():
    upward = [f"{m} (layer {_layer(m)}) imports {t} (layer {_layer(t)})"
              for m in MODULES if m != "clar_rl" for t in sorted(_imports(m, top_level_only=False))
              if _layer(t) > _layer(m)]
    assert not upward, "upward imports:\n" + "\n".join(upward)


def test_every_module_imports_in_a_fresh_interpreter():
    """Deepest modules first, so a module that only imports because another one ran before it
    (an order-dependent cycle) fails here."""
    order = sorted(MODULES, key=lambda m: (-m.count("."), m), reverse=False)
    code = "import importlib, sys\nfor m in sys.argv[1:]:\n    importlib.import_module(m)\n"
    p = subprocess.run([sys.executable, "-c", code, *order], capture_output=True, text=True, timeout=600,
                       env={"PYTHONPATH": str(SRC), "PATH": "/usr/bin:/bin", "HOME": str(Path.home())})
    assert p.returncode == 0, p.stderr[-3000:]


@pytest.mark.parametrize("module", ["clar_rl.bc_tables", "clar_rl.camera_sweep"])
def test_experiment_code_lives_in_clar_rl_experiments(module):
    """The paper's tables and the camera sweep moved to clar_rl.experiments (no alias beside the core)."""
    assert module not in MODULES
    assert f"clar_rl.experiments.{module.rsplit('.', 1)[1].removeprefix('bc_')}" in MODULES


def test_every_top_level_entry_has_a_layer():
    """The folders are the layers: every top-level package or module of clar_rl is in LAYERS (and
    nothing else is), and at most two modules sit directly under src/clar_rl besides __init__.py."""
    top = {p.stem for p in PACKAGE.iterdir() if (p.is_dir() and (p / "__init__.py").exists())
           or (p.suffix == ".py" and p.name != "__init__.py")}
    assert top == set(LAYERS), f"not in LAYERS: {sorted(top - set(LAYERS))}; no such folder: {sorted(set(LAYERS) - top)}"
    modules = sorted(p.name for p in PACKAGE.glob("*.py") if p.name != "__init__.py")
    assert len(modules) <= 2, modules



def _public_sibling_imports(module: str, path: Path, source: str) -> list[str]:
    """The ``from <module>.<public submodule or subpackage> import ...`` statements of the package
    ``__init__`` at ``path`` (only its private ``_x`` modules are fine: a subpackage keeps its own names)."""
    out = []
    for node in ast.parse(source).body:
        if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith(module + "."):
            first = node.module[len(module) + 1:].split(".")[0]
            if not first.startswith("_"):
                out.append(f"{module}: from {node.module} import ...")
    return out


def test_a_package_init_exports_from_private_modules_only():
    """One import path per name: a package's ``__init__`` imports names from its private ``_x``
    modules and subpackages only, never from a public sibling module (which would be a second path
    to the same names: a re-export facade)."""
    offenders = [line for module, path in MODULES.items() if path.name == "__init__.py"
                 for line in _public_sibling_imports(module, path, path.read_text())]
    assert not offenders, offenders


def test_the_facade_check_sees_a_public_sibling():
    init = PACKAGE / "envs" / "__init__.py"
    source = init.read_text()
    assert _public_sibling_imports("clar_rl.envs", init, source) == []
    assert _public_sibling_imports("clar_rl.envs", init, source + "\nfrom clar_rl.envs.sites import x\n") == [
        "clar_rl.envs: from clar_rl.envs.sites import ..."]
    assert _public_sibling_imports("clar_rl.envs", init, source + "\nfrom clar_rl.envs.warp import x\n") == [
        "clar_rl.envs: from clar_rl.envs.warp import ..."]
    assert _public_sibling_imports("clar_rl.envs", init, source + "\nfrom clar_rl.envs._scene import x\n") == []
