"""Build the installable Blender extension zip (no bpy needed).

The zip holds the add-on's Python packages at its root with the manifest and, for a
platform, the wheels of every dependency Blender does not ship (listed in the zipped
manifest's ``wheels``; Blender installs them offline into its extension site-packages when
the extension is installed). Blender bundles numpy, so numpy's wheels are left out: a
second numpy beside Blender's would clash.
"""
from __future__ import annotations

import importlib.metadata
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

PACKAGES = ("core", "model", "operators", "panels", "blender", "synth", "bench", "convert")
TOP_FILES = ("__init__.py", "__main__.py", "cli.py", "batch.py", "blender_manifest.toml", "LICENSE")
DATA_SUFFIXES = (".py", ".pt", ".json")

# What Align CADs, keypoint-pair alignment and the exports import inside Blender (the
# synthetic data generator and the benchmark plots are not part of the add-on's work).
RUNTIME_DEPENDENCIES = ("torch", "scipy", "trimesh", "embreex", "cma")   # embreex: scan visibility rays
BLENDER_SHIPS = ("numpy",)
# Blender's platform names and the wheel platform tags pip may take for each.
PLATFORM_TAGS = {
    "linux-x64": ("manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64", "linux_x86_64"),
    "windows-x64": ("win_amd64",),
    "macos-arm64": ("macosx_14_0_arm64", "macosx_12_0_arm64", "macosx_11_0_arm64"),
}
BLENDER_PYTHON = "3.11"   # Blender 4.2 to 5.0


def read_manifest(root: Path) -> dict:
    with open(root / "blender_manifest.toml", "rb") as f:
        return tomllib.load(f)


def extension_files(root: Path) -> list[Path]:
    files = [root / name for name in TOP_FILES if (root / name).is_file()]
    for package in PACKAGES:
        files += sorted(p for p in (root / package).rglob("*")
                        if p.is_file() and p.suffix in DATA_SUFFIXES and "__pycache__" not in p.parts)
    return files


def pinned_requirements(names=RUNTIME_DEPENDENCIES) -> list[str]:
    """``name==version`` of each dependency as installed here (the versions the tests ran
    with), without local labels such as torch's ``+cpu``."""
    out = []
    for name in names:
        try:
            version = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            raise RuntimeError(f"{name} is not installed here, so its version cannot be pinned: "
                               f"pip install {name}, or pass requirements explicitly") from None
        out.append(f"{name}=={version.split('+')[0]}")
    return out


def download_wheels(platform: str, dest: Path, requirements: list[str]) -> list[Path]:
    """The wheels of ``requirements`` and everything they need for one Blender platform
    (pip resolves for Blender's Python, not this one), less what Blender ships."""
    if platform not in PLATFORM_TAGS:
        raise ValueError(f"unknown platform {platform!r}: one of {', '.join(PLATFORM_TAGS)}")
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    for stale in dest.glob("*.whl"):  # wheels of an earlier build must not slip into this one
        stale.unlink()
    cmd = [sys.executable, "-m", "pip", "download", "-q", "--only-binary=:all:", "--dest", str(dest),
           "--python-version", BLENDER_PYTHON, "--implementation", "cp", "--abi", f"cp{BLENDER_PYTHON.replace('.', '')}",
           "--abi", "abi3", "--abi", "none"]
    for tag in PLATFORM_TAGS[platform]:
        cmd += ["--platform", tag]
    proc = subprocess.run(cmd + list(requirements), capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"pip could not fetch the {platform} wheels of {' '.join(requirements)}:\n"
                           f"{proc.stderr.strip()[-2000:]}")
    return sorted(w for w in dest.glob("*.whl") if _distribution(w) not in BLENDER_SHIPS)


def _distribution(wheel: Path) -> str:
    return wheel.name.split("-")[0].lower().replace("_", "-")


def build_extension(root: Path, out_dir: Path, wheels: list[Path] = (), platform: str | None = None) -> Path:
    """Write ``<out_dir>/scan2cad-<version>.zip`` (``-<platform>`` added when the zip is for
    one platform, as Blender's split-platform builds name them) and return its path."""
    root, out_dir = Path(root), Path(out_dir)
    manifest = read_manifest(root)
    out_dir.mkdir(parents=True, exist_ok=True)
    suffix = f"-{platform.replace('-', '_')}" if platform else ""
    target = out_dir / f"{manifest['id']}-{manifest['version']}{suffix}.zip"
    tmp = target.with_suffix(".zip.tmp")
    manifest_text = (root / "blender_manifest.toml").read_text()
    extra = []
    if platform:
        extra.append(f'platforms = ["{platform}"]')
    if wheels:
        extra.append("wheels = [" + ", ".join(f'"./wheels/{Path(w).name}"' for w in wheels) + "]")
    if extra:
        # Top-level keys must come before the first table ([permissions]).
        head, sep, tail = manifest_text.partition("\n[")
        manifest_text = f"{head.rstrip()}\n\n" + "\n".join(extra) + f"\n{sep}{tail}"
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
        for path in extension_files(root):
            rel = path.relative_to(root).as_posix()
            if rel == "blender_manifest.toml":
                z.writestr(rel, manifest_text)
            else:
                z.write(path, rel)
        for wheel in wheels:
            # Wheels are zips already: stored, not compressed again.
            z.write(wheel, f"wheels/{Path(wheel).name}", compress_type=zipfile.ZIP_STORED)
    tmp.replace(target)
    return target
