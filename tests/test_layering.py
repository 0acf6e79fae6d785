"""The dependency direction of ../shared/DESIGN.md, read from the source of every module (import
statements anywhere in the file, including lazy ones inside functions, and
`importlib.import_module("...")` with a literal name):

- `datagen` may import `slamformer.core` and nothing else of `slamformer`, never `training`,
  never torch (it runs where torch is absent);
- `slamformer` imports neither `datagen` nor `training`.
`training` may import both. The checker is tested on sources that break each rule."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("slamformer", "datagen", "training")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imported_modules(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in `source`, relative ones resolved against
    `module` (a package's own name when `is_package`)."""
    package = module if is_package else module.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            found.append((node.lineno, prefix))
            # `from pkg import sub` may import a submodule: count `pkg.sub` too
            found += [(node.lineno, f"{prefix}.{alias.name}") for alias in node.names if alias.name != "*"]
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            name = node.args[0].value
            if not name.startswith("."):
                found.append((node.lineno, name))
    return found


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def violations(module: str, imports: list[tuple[int, str]]) -> list[str]:
    out = []
    top = module.split(".")[0]
    for line, name in imports:
        why = None
        if top == "datagen":
            if _under(name, "training"):
                why = "datagen never imports training"
            elif _under(name, "slamformer") and not _under(name, "slamformer.core") and name != "slamformer":
                why = "datagen imports only slamformer.core of slamformer"
            elif _under(name, "torch"):
                why = "datagen never imports torch"
        elif top == "slamformer" and (_under(name, "datagen") or _under(name, "training")):
            why = "slamformer imports neither datagen nor training"
        if why:
            out.append(f"{module}:{line}: imports {name} ({why})")
    return out


def all_modules() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py"))


def test_every_module_follows_the_layering():
    paths = all_modules()
    assert len(paths) > 50 and {module_name(p).split(".")[0] for p in paths} == set(PACKAGES)
    problems = []
    for path in paths:
        mod = module_name(path)
        problems += violations(mod, imported_modules(path.read_text(), mod, path.name == "__init__.py"))
    assert problems == [], "\n".join(problems)


@pytest.mark.parametrize("module,source,bad", [
    ("datagen.x", "from training.data import reader", True),
    ("datagen.x", "def f():\n    import torch\n", True),  # lazy imports count
    ("datagen.sub.x", "from ...training import data", True),  # relative, resolved
    ("datagen.x", "from slamformer import model", True),  # a submodule other than core
    ("datagen.x", "import slamformer.checkpoint", True),
    ("datagen.x", "import importlib\nimportlib.import_module('training.data')", True),
    ("slamformer.x", "from datagen import shards", True),
    ("slamformer.slam.x", "from ...training import evaluate", True),
    ("datagen.x", "from slamformer.core.io import atomic_path\nfrom slamformer.core import geometry", False),
    ("datagen.sim.x", "from ..scenes.base import SceneDescription\nfrom . import camera", False),
    ("training.x", "from datagen.shards import decode_sample\nimport torch\nfrom slamformer import model", False),
])
def test_the_checker_can_fail(module, source, bad):
    assert bool(violations(module, imported_modules(source, module))) is bad
