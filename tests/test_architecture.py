"""The import direction of docs/architecture.md: the maths imports no Lightning, no simulator and no data layer."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "scvc_lightning"
MATHS = ("batch_keys", "blocks", "edm", "preconditioning", "consistency", "latents", "sampling", "metric_keys", "metrics",
         "stats", "cameras", "seeding")
# what a maths module may import from the package besides the maths: the Denoiser protocol (sampling types with it)
ALLOWED_OUTSIDE_MATHS = ("scvc_lightning.denoisers.base",)
HEAVY = ("lightning", "pytorch_lightning", "robosuite", "mujoco")


def package_imports(path: Path) -> list[str]:
    """Every absolute ``scvc_lightning...`` module a file imports, at any depth (lazy imports included)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # `from scvc_lightning import edm` imports the module scvc_lightning.edm
            found += ([f"{node.module}.{a.name}" for a in node.names] if node.module == "scvc_lightning"
                      else [node.module])
        elif isinstance(node, ast.ImportFrom) and node.level:
            raise AssertionError(f"{path}: relative import; the package uses absolute imports")
    return [m for m in found if m == "scvc_lightning" or m.startswith("scvc_lightning.")]


def is_allowed(module: str) -> bool:
    parts = module.split(".")
    return (len(parts) == 2 and parts[1] in MATHS) or module in ALLOWED_OUTSIDE_MATHS


def test_the_maths_list_is_the_documented_one():
    doc = (PACKAGE.parents[1] / "docs" / "architecture.md").read_text()
    maths_row = next(line for line in doc.splitlines() if line.startswith("| maths |"))
    assert {m[:-3] for m in maths_row.split("|")[2].replace("`", "").replace(",", " ").split()} == set(MATHS)
    assert all((PACKAGE / f"{m}.py").is_file() for m in MATHS)


@pytest.mark.parametrize("name", MATHS)
def test_maths_module_imports_only_the_maths(name):
    imports = package_imports(PACKAGE / f"{name}.py")
    bad = [m for m in imports if not is_allowed(m)]
    assert not bad, f"scvc_lightning.{name} imports {bad}; the maths may import only {MATHS} and " \
                    f"{ALLOWED_OUTSIDE_MATHS} (docs/architecture.md)"


def test_the_static_check_sees_a_violation(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("from scvc_lightning import edm\n\ndef f():\n    from scvc_lightning.data import schema\n"
                   "    import scvc_lightning.sim.env\n")
    imports = package_imports(bad)
    assert imports == ["scvc_lightning.edm", "scvc_lightning.data", "scvc_lightning.sim.env"]
    assert [m for m in imports if not is_allowed(m)] == ["scvc_lightning.data", "scvc_lightning.sim.env"]


PROBE = """
import importlib, json, sys
importlib.import_module(sys.argv[1])
heavy = sys.argv[2].split(",")
print(json.dumps(sorted(n for n in sys.modules if any(n == h or n.startswith(h + ".") for h in heavy))))
"""


def loaded_heavy(module: str) -> list[str]:
    """The heavy modules that importing ``module`` in a fresh interpreter loads."""
    out = subprocess.run([sys.executable, "-c", PROBE, module, ",".join(HEAVY)], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout)


@pytest.mark.parametrize("name", MATHS)
def test_importing_a_maths_module_loads_no_lightning_and_no_simulator(name):
    assert loaded_heavy(f"scvc_lightning.{name}") == []


def test_the_import_probe_sees_lightning():
    assert "lightning" in loaded_heavy("scvc_lightning.module")
