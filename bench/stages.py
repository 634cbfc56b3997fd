"""Speed and memory of the stages between meshes and the network:
scan voxelisation (a 10 m x 10 m x 3 m scan), CAD distance fields, Harris keypoints.

Each measurement runs in a fresh process, so its peak resident memory is its own.
"""
from __future__ import annotations

import json
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .host import machine


def make_big_scan(path: Path, seed: int = 0) -> dict:
    """A simulated scan of a furnished 10 m x 10 m x 3 m office (the benchmark's input)."""
    from ..synth.cad_library import FAMILIES, make_model
    from ..synth.dataset import scene_geometry
    from ..synth.rooms import ModelPool, Room, furnish
    from ..synth.scanning import scan_room

    rng = np.random.default_rng(seed)
    models = [make_model(f.name, seed, i) for f in FAMILIES for i in range(4)]
    room = furnish(Room([(0.0, 0.0, 10.0, 10.0)], 3.0, False, kind="office"), ModelPool(models, rng), rng)
    _, mesh, _ = scan_room(scene_geometry(room, rng), room, rng, 300)
    mesh.export(path)
    return {"vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces)), "objects": len(room.placements)}


def _child(job: str, *args: str) -> dict:
    proc = subprocess.run([sys.executable, "-m", "scan2cad.bench.stages", job, *args], capture_output=True, text=True)
    if proc.returncode:
        raise RuntimeError(f"benchmark step {job} failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _peak_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20  # kilobytes on Linux


def _job_voxelise(mesh_path: str) -> dict:
    from ..core.keypoints import harris_keypoints
    from ..core.meshes import load_scan_mesh
    from ..core.scan_sdf import scan_sdf_from_mesh

    mesh = load_scan_mesh(mesh_path)
    started = time.perf_counter()
    sdf = scan_sdf_from_mesh(mesh)
    seconds = time.perf_counter() - started
    peak = _peak_gib()
    started = time.perf_counter()
    kp = harris_keypoints(sdf)
    return {"seconds": seconds, "peak_gib": peak, "voxels": int(np.prod(sdf.shape)), "shape": list(sdf.shape),
            "known_share": float(sdf.known.mean()), "harris_seconds": time.perf_counter() - started,
            "keypoints": int(len(kp.positions))}


def _job_cad_df(count: str) -> dict:
    from ..core.cad_df import cached_distance_field, distance_field
    from ..core.meshes import load_cad_mesh
    from ..synth.cad_library import FAMILIES, make_model

    n = int(count)
    with tempfile.TemporaryDirectory() as tmp:
        paths = []
        for i in range(n):
            m = make_model(FAMILIES[i % len(FAMILIES)].name, 7, i // len(FAMILIES))
            p = Path(tmp) / f"{i}.obj"
            m.mesh.export(p, file_type="obj", include_normals=False, include_texture=False)
            paths.append(p)
        times = []
        for p in paths:
            mesh = load_cad_mesh(p)
            started = time.perf_counter()
            distance_field(mesh)
            times.append(time.perf_counter() - started)
        cache = Path(tmp) / "cache"
        first = []
        for p in paths:
            started = time.perf_counter()
            cached_distance_field(p, cache)
            first.append(time.perf_counter() - started)
        again = []
        for p in paths:
            started = time.perf_counter()
            cached_distance_field(p, cache)
            again.append(time.perf_counter() - started)
    return {"models": n, "df_seconds_median": float(np.median(times)), "df_seconds_max": float(np.max(times)),
            "with_mesh_loading_median": float(np.median(first)), "cached_median": float(np.median(again)),
            "peak_gib": _peak_gib()}


def run(out: Path, repeats: int = 3, cad_models: int = 100) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    mesh_path = out / "scan_10x10x3.ply"
    scan = make_big_scan(mesh_path) if not mesh_path.is_file() else {"reused": True}
    runs = [_child("voxelise", str(mesh_path)) for _ in range(repeats)]
    cad = _child("cad_df", str(cad_models))
    report = {
        "command": "scan2cad bench-stages --out " + str(out),
        "machine": f"{machine()}, Python {platform.python_version()}",
        "scan": scan,
        "voxelise_seconds_median": float(np.median([r["seconds"] for r in runs])),
        "voxelise_seconds_all": [r["seconds"] for r in runs],
        "voxelise_peak_gib_max": float(max(r["peak_gib"] for r in runs)),
        "grid_voxels": runs[0]["voxels"], "grid_shape": runs[0]["shape"], "known_share": runs[0]["known_share"],
        "harris_seconds_median": float(np.median([r["harris_seconds"] for r in runs])),
        "keypoints": runs[0]["keypoints"],
        "cad_df": cad,
    }
    (out / "stages.json").write_text(json.dumps(report, indent=1))
    (out / "stages.md").write_text(
        "| stage | figure |\n|---|---|\n"
        f"| scan SDF from a mesh, {report['grid_voxels'] / 1e6:.1f} M voxels ({' x '.join(map(str, report['grid_shape']))}) "
        f"| {report['voxelise_seconds_median']:.1f} s median of {repeats}, peak {report['voxelise_peak_gib_max']:.2f} GiB |\n"
        f"| Harris keypoints on it | {report['harris_seconds_median']:.1f} s, {report['keypoints']} keypoints |\n"
        f"| CAD distance field 32^3 ({cad['models']} models) | {1000 * cad['df_seconds_median']:.0f} ms median, "
        f"{1000 * cad['df_seconds_max']:.0f} ms max; {1000 * cad['with_mesh_loading_median']:.0f} ms with mesh loading "
        f"and caching; {1000 * cad['cached_median']:.1f} ms from the cache |\n")
    return report


if __name__ == "__main__":
    job, *rest = sys.argv[1:]
    result = {"voxelise": _job_voxelise, "cad_df": _job_cad_df}[job](*rest)
    print(json.dumps(result))
