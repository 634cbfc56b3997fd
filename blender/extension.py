"""Build the installable Blender extension zip (no bpy needed).

The zip holds the add-on's Python packages at its root with the manifest, and, when
given, wheels of pure-Python dependencies Blender does not ship (listed in the zipped
manifest's ``wheels``, which Blender installs offline into its extension site-packages).
"""
from __future__ import annotations

import tomllib
import zipfile
from pathlib import Path

PACKAGES = ("core", "model", "operators", "panels", "blender", "synth", "bench")
TOP_FILES = ("__init__.py", "__main__.py", "cli.py", "batch.py", "blender_manifest.toml", "LICENSE")
DATA_SUFFIXES = (".py", ".pt", ".json")


def read_manifest(root: Path) -> dict:
    with open(root / "blender_manifest.toml", "rb") as f:
        return tomllib.load(f)


def extension_files(root: Path) -> list[Path]:
    files = [root / name for name in TOP_FILES if (root / name).is_file()]
    for package in PACKAGES:
        files += sorted(p for p in (root / package).rglob("*")
                        if p.is_file() and p.suffix in DATA_SUFFIXES and "__pycache__" not in p.parts)
    return files


def build_extension(root: Path, out_dir: Path, wheels: list[Path] = ()) -> Path:
    """Write ``<out_dir>/scan2cad-<version>.zip`` and return its path."""
    root, out_dir = Path(root), Path(out_dir)
    manifest = read_manifest(root)
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / f"{manifest['id']}-{manifest['version']}.zip"
    tmp = target.with_suffix(".zip.tmp")
    manifest_text = (root / "blender_manifest.toml").read_text()
    if wheels:
        listed = ", ".join(f'"./wheels/{Path(w).name}"' for w in wheels)
        # Top-level keys must come before the first table ([permissions]).
        head, sep, tail = manifest_text.partition("\n[")
        manifest_text = f"{head.rstrip()}\n\nwheels = [{listed}]\n{sep}{tail}"
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
        for path in extension_files(root):
            rel = path.relative_to(root).as_posix()
            if rel == "blender_manifest.toml":
                z.writestr(rel, manifest_text)
            else:
                z.write(path, rel)
        for wheel in wheels:
            z.write(wheel, f"wheels/{Path(wheel).name}")
    tmp.replace(target)
    return target
