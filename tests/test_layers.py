"""The package's folders are its layers: each module imports only its own layer and the ones before it.

    config / errors / _version  ->  core  ->  planning  ->  agent  ->  evaluation, wrappers  ->  scenarios, tools  ->  cli

The imports are read from the source (ast), lazy ones inside functions included, so a backward import
fails here before it can grow into a cycle. The lower layers are also kept free of the simulator and of
plotting, and importing the package does not import highway-env.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "cilqr_agent"
RANK = {"_version": 0, "config": 0, "errors": 0, "core": 1, "planning": 2, "agent": 3, "evaluation": 4,
        "wrappers": 4, "scenarios": 5, "tools": 5, "presets": 5, "cli": 6}
# Third-party packages a layer may not import, because the layer must work without them.
FORBIDDEN = {"core": {"highway_env", "gymnasium", "matplotlib"},
             "planning": {"highway_env", "gymnasium", "matplotlib"}}


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE)
        if rel == Path("__init__.py"):
            continue  # the package's front door re-exports every layer
        yield path, rel


def _layer(rel: Path) -> str:
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _imports(path: Path, rel: Path):
    """``(line, absolute module name)`` of every import in the file."""
    package = ["cilqr_agent", *rel.parts[:-1]]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module
            if node.module is None or (node.level and not node.module):
                for alias in node.names:  # from . import x: x may itself be a module
                    yield node.lineno, f"{module}.{alias.name}"
            else:
                yield node.lineno, module


def _layer_of_module(name: str) -> str | None:
    parts = name.split(".")
    if parts[0] != "cilqr_agent" or len(parts) < 2:
        return None
    return parts[1]


@pytest.mark.parametrize("path,rel", list(_modules()), ids=lambda v: str(v) if isinstance(v, Path) else "")
def test_imports_follow_the_layers(path, rel):
    here = _layer(rel)
    assert here in RANK, f"{rel}: a module outside the known layers {sorted(RANK)}"
    backward = []
    for line, name in _imports(path, rel):
        there = _layer_of_module(name)
        if name == "cilqr_agent":
            backward.append(f"line {line}: imports the package itself (import the module that defines the name)")
        elif there is not None and there in RANK and RANK[there] > RANK[here]:
            backward.append(f"line {line}: {name} (layer {there!r} comes after {here!r})")
        elif there is not None and there in RANK and RANK[there] == RANK[here] > 0 and there != here:
            backward.append(f"line {line}: {name} (layer {there!r} is a peer of {here!r})")
        top = name.split(".")[0]
        if top in FORBIDDEN.get(here, ()):
            backward.append(f"line {line}: {name} (the {here!r} layer works without {top})")
    assert not backward, f"{rel} imports against the layers:\n  " + "\n  ".join(backward)


def test_the_layer_table_knows_every_folder():
    folders = {p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert folders <= set(RANK), f"folders without a rank in the layer test: {sorted(folders - set(RANK))}"


def test_importing_the_package_does_not_import_the_simulator():
    code = ("import sys, cilqr_agent; heavy = [m for m in ('highway_env', 'matplotlib', 'ray', 'casadi') "
            "if m in sys.modules]; print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"import cilqr_agent imported {out.stdout.strip()}"
