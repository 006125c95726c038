"""Import rules of the installed packages (DESIGN §4): dependencies point one way, no cycles.

Every ``import`` and ``from`` statement of every module of ``rl_roa`` (``rl_roa/``),
``rl_roa.envs`` (``envs/``) and ``rl_roa.callbacks`` (``callbacks/``) is read with ``ast``:
at module level, inside functions and in ``if TYPE_CHECKING:`` blocks, and so are
``importlib.import_module("...")`` and ``__import__("...")`` calls with a literal name.

- **Layers** (:data:`RULES`). The *engine* is every ``rl_roa`` module outside
  ``rl_roa.envs``, ``rl_roa.callbacks`` and the applications package ``rl_roa.apps``.
  ``TYPE_CHECKING`` imports count: an engine signature naming an SB3 type depends on SB3
  all the same.
- **Cycles**: the graph of ``rl_roa`` modules with an edge for every import, inside functions
  too, must have no strongly connected component of more than one module. Not counted:
  ``TYPE_CHECKING`` imports (they never run; they are how a module names a type of a module
  that imports it) and imports of a module's own ancestor package (always initialised before
  the module runs, so the import loads nothing).
- **Runtime**: every engine module imports in a fresh interpreter where SB3, the envs, the
  callbacks and the applications cannot be imported.

:func:`violations` returns the broken rules as ``file:line`` messages;
``test_a_planted_violation_is_reported`` plants one in a copy of the sources to show that the
rule test can fail.
"""

from __future__ import annotations

import ast
import json
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import NamedTuple

import networkx as nx
import pytest

ROOT = Path(__file__).resolve().parents[1]

SB3 = ("stable_baselines3", "sb3_contrib", "rl_zoo3")
#: Layers by package prefix, most specific first; any other ``rl_roa`` module is the engine.
LAYERS = (("rl_roa.envs", "envs"), ("rl_roa.callbacks", "callbacks"), ("rl_roa.apps", "apps"))


class Rule(NamedTuple):
    """A module of ``layer`` imports nothing at or below ``forbidden``."""

    layer: str
    forbidden: str
    why: str


RULES = (
    Rule("engine", "rl_roa.envs", "the engine knows no benchmark env"),
    Rule("engine", "rl_roa.callbacks", "the engine knows no training callback"),
    Rule("engine", "rl_roa.apps", "the applications sit on top of the engine"),
    *(Rule("engine", m, "the engine imports without SB3") for m in SB3),
    Rule("envs", "rl_roa.callbacks", "the envs know no training callback"),
    Rule("envs", "rl_roa.apps", "the applications sit on top of the envs"),
    *(Rule("envs", m, "the envs import without SB3") for m in SB3),
    Rule("callbacks", "rl_roa.apps", "the applications sit on top of the callbacks"),
)

#: Imports that fail in the runtime check.
BLOCKED = (*SB3, *(prefix for prefix, _ in LAYERS))


class Import(NamedTuple):
    """One imported module: who imports it, where, and whether only for type checkers."""

    module: str
    path: str
    line: int
    target: str
    type_only: bool


def within(module: str, prefix: str) -> bool:
    """``module`` is ``prefix`` or lies below it."""
    return module == prefix or module.startswith(prefix + ".")


def layer(module: str) -> str:
    """The layer of an ``rl_roa`` module."""
    return next((name for prefix, name in LAYERS if within(module, prefix)), "engine")


def package_dirs(root: Path) -> dict[str, Path]:
    """Package name -> source directory, from ``[tool.setuptools] package-dir``."""
    config = tomllib.loads((root / "pyproject.toml").read_text(encoding="utf-8"))
    return {pkg: root / d for pkg, d in config["tool"]["setuptools"]["package-dir"].items()}


def modules(root: Path) -> dict[str, Path]:
    """Every module of the installed packages: dotted name -> file."""
    out = {}
    for pkg, base in package_dirs(root).items():
        for path in sorted(base.rglob("*.py")):
            parts = path.relative_to(base).with_suffix("").parts
            if "__pycache__" in parts:
                continue
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join((pkg, *parts))] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _literal_import(call: ast.Call) -> str | None:
    """The module named by ``importlib.import_module("m")`` or ``__import__("m")``."""
    func = call.func
    name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
    if name not in ("import_module", "__import__") or not call.args:
        return None
    arg = call.args[0]
    if isinstance(arg, ast.Constant) and isinstance(arg.value, str) and arg.value[:1] != ".":
        return arg.value
    return None


def imports(module: str, path: Path, known: set[str], root: Path) -> list[Import]:
    """Every module that ``module`` (source ``path``) imports, anywhere in the file."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    rel = path.relative_to(root).as_posix()
    found: list[Import] = []

    def add(node: ast.AST, target: str, type_only: bool) -> None:
        found.append(Import(module, rel, node.lineno, target, type_only))

    def visit(node: ast.AST, type_only: bool) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.body:
                visit(child, True)
            for child in node.orelse:
                visit(child, type_only)
            return
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(node, alias.name, type_only)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1])
                base = f"{base}.{node.module}" if node.module else base
            else:
                base = node.module
            subs = (f"{base}.{alias.name}" for alias in node.names)
            targets = {sub if sub in known else base for sub in subs}
            for target in sorted(targets):
                add(node, target, type_only)
        elif isinstance(node, ast.Call) and (target := _literal_import(node)):
            add(node, target, type_only)
        for child in ast.iter_child_nodes(node):
            visit(child, type_only)

    visit(tree, False)
    return found


def all_imports(root: Path) -> list[Import]:
    """The imports of every module of the installed packages under ``root``."""
    mods = modules(root)
    known = set(mods)
    return [imp for m, path in mods.items() for imp in imports(m, path, known, root)]


def layer_violations(found: list[Import]) -> list[str]:
    """One message per import that breaks a rule of :data:`RULES`."""
    out = []
    for imp in found:
        for rule in RULES:
            if layer(imp.module) == rule.layer and within(imp.target, rule.forbidden):
                out.append(
                    f"{imp.path}:{imp.line}: {imp.module} imports {imp.target} — "
                    f"{rule.layer} must not import {rule.forbidden} ({rule.why})"
                )
    return out


def cycle_violations(found: list[Import], known: set[str]) -> list[str]:
    """One message per import cycle: its modules and, for each edge in it, the first import."""
    graph = nx.DiGraph()
    graph.add_nodes_from(known)
    first: dict[tuple[str, str], Import] = {}
    for imp in found:
        src, dst = imp.module, imp.target
        if imp.type_only or dst not in known or src == dst or within(src, dst):
            continue
        graph.add_edge(src, dst)
        first.setdefault((src, dst), imp)
    out = []
    for scc in nx.strongly_connected_components(graph):
        if len(scc) < 2:
            continue
        members = sorted(scc)
        edges = sorted(
            (first[e] for e in graph.subgraph(scc).edges), key=lambda i: (i.path, i.line)
        )
        where = "; ".join(f"{i.path}:{i.line} {i.module} -> {i.target}" for i in edges)
        out.append(f"import cycle among {', '.join(members)}: {where}")
    return sorted(out)


def violations(root: Path = ROOT) -> list[str]:
    """Every broken import rule of the sources under ``root``, as ``file:line`` messages."""
    found = all_imports(root)
    return layer_violations(found) + cycle_violations(found, set(modules(root)))


def engine_modules(root: Path = ROOT) -> list[str]:
    """The modules of the engine layer."""
    return sorted(m for m in modules(root) if layer(m) == "engine")


# ---------------------------------------------------------------------- the rules


def test_import_rules_hold():
    broken = violations()
    assert not broken, "\n".join(broken)


# Each case: file, code appended to it, the line of that code holding the import (from 1),
# a part of the message it must produce.
PLANTED = {
    "function-level SB3 import in the engine": (
        "rl_roa/grid.py",
        "def _planted():\n    import stable_baselines3\n",
        2,
        "rl_roa.grid imports stable_baselines3 — engine must not import stable_baselines3",
    ),
    "TYPE_CHECKING import of the callbacks in the engine": (
        "rl_roa/roa.py",
        "from typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n"
        "    from rl_roa.callbacks import RoACallback\n",
        4,
        "rl_roa.roa imports rl_roa.callbacks — engine must not import rl_roa.callbacks",
    ),
    "relative import of the envs in an engine subpackage": (
        "rl_roa/baselines/_common.py",
        "from .. import envs\n",
        1,
        "rl_roa.baselines._common imports rl_roa.envs — engine must not import rl_roa.envs",
    ),
    "importlib import of sb3_contrib in the envs": (
        "envs/base.py",
        "def _planted():\n    import importlib\n\n    importlib.import_module('sb3_contrib')\n",
        4,
        "rl_roa.envs.base imports sb3_contrib — envs must not import sb3_contrib",
    ),
    "callbacks importing the applications": (
        "callbacks/recorder.py",
        "def _planted():\n    from rl_roa.apps import cli\n",
        2,
        "rl_roa.callbacks.recorder imports rl_roa.apps.cli — callbacks must not import rl_roa.apps",
    ),
    "a cycle through a function-level import": (
        "rl_roa/grid.py",
        "def _planted():\n    from rl_roa.roa import roa_labels\n",
        2,
        "rl_roa.grid -> rl_roa.roa",
    ),
}


@pytest.mark.parametrize("case", list(PLANTED))
def test_a_planted_violation_is_reported(case, tmp_path):
    file, code, offset, expected = PLANTED[case]
    for d in set(package_dirs(ROOT).values()):
        shutil.copytree(d, tmp_path / d.relative_to(ROOT), ignore=shutil.ignore_patterns("*.pyc"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    target = tmp_path / file
    source = target.read_text(encoding="utf-8").rstrip("\n") + "\n\n\n"
    target.write_text(source + code, encoding="utf-8")
    line = source.count("\n") + offset

    new = sorted(set(violations(tmp_path)) - set(violations(ROOT)))
    assert any(f"{file}:{line}" in v and expected in v for v in new), "\n".join(new)


def test_every_package_directory_is_installed():
    # A package missing from pyproject's `packages` is absent from a wheel: the rules would
    # read modules that users never get.
    config = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    installed = set(config["tool"]["setuptools"]["packages"])
    packages = {m for m, path in modules(ROOT).items() if path.name == "__init__.py"}
    assert packages == installed


def test_the_engine_imports_without_sb3_envs_callbacks_or_apps():
    code = f"""
import importlib, importlib.abc, json, sys

BLOCKED = {BLOCKED!r}


class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if any(name == b or name.startswith(b + ".") for b in BLOCKED):
            raise ImportError(f"blocked: {{name}}", name=name)
        return None


sys.meta_path.insert(0, Block())
failed, optional = {{}}, {{}}
for m in json.loads(sys.argv[1]):
    try:
        importlib.import_module(m)
    except ImportError as exc:
        missing = exc.name or ""
        blocked = any(missing == b or missing.startswith(b + ".") for b in BLOCKED)
        (failed if blocked else optional)[m] = str(exc)
leaked = sorted(m for m in sys.modules if any(m == b or m.startswith(b + ".") for b in BLOCKED))
print(json.dumps({{"failed": failed, "optional": optional, "leaked": leaked}}))
"""
    done = subprocess.run(
        [sys.executable, "-c", code, json.dumps(engine_modules())],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads(done.stdout.splitlines()[-1])
    assert not report["failed"], report["failed"]
    assert not report["leaked"], report["leaked"]
