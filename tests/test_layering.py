"""The house's rules: imports flow one way, and serving needs none of the extras.

    model  <-  registration, datasets  <-  sim, index  <-  training, service

Every import statement is checked, also those inside functions (they run later, but they
still make a package depend on another).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("model", "registration", "datasets", "sim", "index", "training", "service")
ALLOWED = {
    "model": {"model"},
    "registration": {"model", "registration"},
    "datasets": {"model", "datasets"},
    "sim": {"model", "datasets", "sim"},
    "index": {"model", "registration", "datasets", "index"},
    "training": {"model", "registration", "datasets", "index", "training"},
    "service": {"model", "registration", "datasets", "index", "service"},
}
# The demo is the top of the house: it simulates a town, builds its index and serves it.
EXCEPTIONS = {("service/demo.py", "sim")}
EXTRAS = ("trimesh", "embreex", "matplotlib")  # rpr[sim] and rpr[train]


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def _modules():
    for package in PACKAGES:
        for path in sorted((REPO / package).rglob("*.py")):
            yield package, path


def test_imports_flow_one_way():
    wrong = []
    for package, path in _modules():
        rel = path.relative_to(REPO).as_posix()
        for name in _imports(path) & set(PACKAGES):
            if name not in ALLOWED[package] and (rel, name) not in EXCEPTIONS:
                wrong.append(f"{rel} imports {name}")
    assert not wrong, "imports against the flow:\n" + "\n".join(wrong)


def test_the_rule_catches_an_upward_import(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from service.app import create_app\n")
    assert "service" in _imports(bad) and "service" not in ALLOWED["model"]


def test_model_is_torch_and_numpy_only():
    third_party = set()
    for package, path in _modules():
        if package == "model":
            third_party |= _imports(path) - set(PACKAGES) - set(sys.stdlib_module_names)
    assert third_party <= {"torch", "numpy", "scipy", "numba"}, third_party


@pytest.mark.parametrize("module", ["service.app", "service.cli", "index.cli", "index.build", "index.store"])
def test_serving_imports_without_the_extras(module):
    """A default install (no rpr[sim], no rpr[train]) can serve and build indexes."""
    blocker = (
        "import sys\n"
        f"class Block:\n"
        f"    def find_spec(self, name, path=None, target=None):\n"
        f"        if name.split('.')[0] in {EXTRAS!r}:\n"
        f"            raise ImportError(f'{{name}} is an extra (blocked by the test)')\n"
        "sys.meta_path.insert(0, Block())\n"
        f"import {module}\n"
        f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {EXTRAS!r} + ('sim', 'training'))\n"
        "assert not bad, bad\n"
    )
    r = subprocess.run([sys.executable, "-c", blocker], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
