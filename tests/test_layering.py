"""The package's layering: no module imports from a layer above its own.

The data flow is data -> features -> heads -> matching -> verification -> methods ->
eval/report (``docs/architecture.md``); each package may import only from its own
package and from lower layers. Only ``training/`` and ``pipeline/`` know Lightning or
Hydra, so everything else can be used from a notebook.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from mspr_torch.paths import PROJECT_ROOT

PACKAGE = PROJECT_ROOT / "mspr_torch"

#: Lowest first; a unit is a subpackage or a top-level module of mspr_torch.
LAYERS: list[set[str]] = [
    {"", "paths", "files", "match", "matmul", "distances"},  # foundations ("" is mspr_torch/__init__)
    {"data"},
    {"features"},
    {"scales"},
    {"heads", "svm"},  # the two kinds of per-scale models
    {"training"},
    {"matching"},
    {"baselines"},
    {"verification"},
    {"methods"},
    {"eval"},
    {"report", "studies", "categorise"},
    {"pipeline"},
    {"online"},  # the streaming localiser loads runs through pipeline's checkpoints
]
FRAMEWORK_MODULES = ("lightning", "pytorch_lightning", "hydra", "omegaconf")
FRAMEWORK_UNITS = {"training", "pipeline", "online"}


def unit_of(module: str) -> str:
    """``mspr_torch.heads.lmnn`` -> ``heads``; ``mspr_torch`` -> ``""``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def layer_of(unit: str) -> int:
    for i, layer in enumerate(LAYERS):
        if unit in layer:
            return i
    raise AssertionError(f"mspr_torch.{unit} has no layer in tests/test_layering.py: add it where it belongs")


def modules() -> list[tuple[str, Path]]:
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PROJECT_ROOT).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out.append((".".join(parts), path))
    return out


def imports_of(module: str, path: Path) -> list[str]:
    """Absolute names of every module ``path`` imports (relative imports resolved)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_pkg = path.name == "__init__.py"
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                base = base if is_pkg else base[:-1]
                base = base[: len(base) - (node.level - 1)]
                names.append(".".join(base + ([node.module] if node.module else [])))
            elif node.module:
                names.append(node.module)
    return names


@pytest.mark.parametrize("module,path", modules(), ids=[m for m, _ in modules()])
def test_no_module_imports_from_a_layer_above(module, path):
    unit = unit_of(module)
    mine = layer_of(unit)
    bad = []
    for name in imports_of(module, path):
        if name != "mspr_torch" and not name.startswith("mspr_torch."):
            if name.split(".")[0] in FRAMEWORK_MODULES and unit not in FRAMEWORK_UNITS:
                bad.append(f"{name} (only {sorted(FRAMEWORK_UNITS)} may use Lightning or Hydra)")
            continue
        other = unit_of(name)
        if other == unit:
            continue
        theirs = layer_of(other)
        if theirs > mine or (theirs == mine and other != ""):
            bad.append(f"mspr_torch.{other} (layer {theirs}; {module} is in layer {mine})")
    assert not bad, f"{module} imports " + ", ".join(bad)


def test_every_unit_has_a_layer():
    units = {unit_of(m) for m, _ in modules()}
    for unit in units:
        layer_of(unit)
