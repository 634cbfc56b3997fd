"""The package, its manifest and its command line, without Blender."""
import json
import math
import subprocess
import sys
import textwrap
import tomllib

import pytest

from conftest import REPO

BLOCK_BPY = textwrap.dedent("""
    import importlib.abc, sys
    class NoBlender(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split('.')[0] in ('bpy', 'bpy_extras', 'mathutils', 'bmesh'):
                raise ImportError('Blender is not available here')
    sys.meta_path.insert(0, NoBlender())
""")


def test_manifest_is_a_valid_extension_manifest():
    with open(REPO / "blender_manifest.toml", "rb") as f:
        m = tomllib.load(f)
    assert m["schema_version"] == "1.0.0" and m["id"] == "scan2cad" and m["type"] == "add-on"
    assert m["blender_version_min"] == "4.2.0"
    assert all(lic.startswith("SPDX:") for lic in m["license"])
    assert 0 < len(m["tagline"]) <= 64 and not m["tagline"].endswith(".")
    assert m["permissions"]["files"]
    with open(REPO / "pyproject.toml", "rb") as f:
        assert tomllib.load(f)["project"]["version"] == m["version"]


def test_package_core_and_model_import_without_blender():
    modules = ["scan2cad", "scan2cad.cli", "scan2cad.model", "scan2cad.synth.dataset", "scan2cad.blender.extension"]
    modules += [f"scan2cad.core.{p.stem}" for p in sorted((REPO / "core").glob("*.py")) if p.stem != "__init__"]
    modules += [f"scan2cad.model.{p.stem}" for p in sorted((REPO / "model").glob("*.py")) if p.stem != "__init__"]
    code = BLOCK_BPY + "import importlib\n" + "".join(f"importlib.import_module({m!r})\n" for m in modules) + \
        "print('imported', len(sys.modules))\n" + \
        "try:\n    import scan2cad.blender.scene\nexcept ImportError as e:\n    print('blocked:', e)\n"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    # Everything imports, and the bpy-side helper really fails: the blocker works.
    assert "imported" in proc.stdout and "blocked: Blender is not available here" in proc.stdout


def test_core_and_model_never_import_bpy():
    for folder in ("core", "model"):
        for path in (REPO / folder).rglob("*.py"):
            text = path.read_text()
            assert "import bpy" not in text and "from bpy" not in text and "mathutils" not in text, path


@pytest.mark.parametrize("command", ["evaluate", "synth", "extension", "scene"])
def test_every_subcommand_explains_itself(command):
    proc = subprocess.run([sys.executable, "-m", "scan2cad", command, "--help"], capture_output=True, text=True)
    assert proc.returncode == 0 and "usage: scan2cad " + command in proc.stdout


def test_console_script_lists_the_jobs():
    proc = subprocess.run([sys.executable, "-m", "scan2cad", "--help"], capture_output=True, text=True)
    assert proc.returncode == 0
    for command in ("evaluate", "scene", "synth", "extension"):
        assert command in proc.stdout


def test_the_installed_package_is_this_folder():
    import scan2cad

    assert REPO.samefile(scan2cad.__path__[0])


def test_demo_data_regenerates_identically(tmp_path):
    """The committed demo/ folder is what its documented command makes."""
    from scan2cad.synth.demo import make_demo_dataset

    make_demo_dataset(tmp_path)
    for path in sorted((REPO / "demo").rglob("*")):
        if path.is_file() and path.name != "README.md":
            rel = path.relative_to(REPO / "demo")
            if path.suffix == ".json":
                # Numbers may differ in their last bit between numpy/scipy builds; meshes must not.
                assert _same_numbers(json.loads((tmp_path / rel).read_text()), json.loads(path.read_text())), rel
            else:
                assert (tmp_path / rel).read_bytes() == path.read_bytes(), rel


def _same_numbers(a, b) -> bool:
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same_numbers(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(_same_numbers(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, (int, float)):
        return math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-14)
    return a == b
