"""Training samples for the correspondence network (paper section 5.3).

Each sample pairs a point of a scan with a CAD model:
- scan: the 63^3 SDF crop centred on the point, padded to 64^3 (values in metres);
- cad: the model's 32^3 distance field;
- heatmap: over the CAD grid, a Gaussian (sigma 2 voxels) at the corresponding CAD point
  and at each of its symmetry-equivalent copies (zero for negatives);
- scale: the model's ground-truth per-axis scale (masked for negatives);
- label: 1 when the point lies on an object of the model's class, else 0.

Positives come from the annotated keypoint pairs and, augmented, from random points of
the CAD surface mapped into the scan by the ground-truth pose (kept when within 3 cm of
the observed scan surface). Negatives come from random scan surface voxels with random
CAD models, and from annotated keypoints with models of another class; positives to
negatives are 1 : 2.

Storage: one shard per scan (``<id_scan>.npz``: crops quantised to int8 in units of
truncation / 127, which keeps 1.2 mm steps; each distinct crop once, zlib-compressed on its
own, as :class:`SampleStore` holds it, so loading copies bytes instead of inflating every
sample's crop and deflating the distinct ones again), plus ``cads.npz`` with the distance
fields of every model the shards refer to, so a DF is stored once, not per sample. Shards
of the layout before (every sample's crop in one deflated array, ``crops``) read the same.
:class:`SampleStore` holds them in memory (compressed) for training, from one folder or
several; :func:`iterate_samples` streams them back for evaluation.

CAD frames: ``cads.npz`` holds each model's field twice, where its file leaves the model
(``dfs``; the samples' CAD points and centres are in this frame) and in the frame the pipeline
feeds the network (``centred_dfs``, with ``to_cad``, from ``core.pipeline.load_cad_model``: the
model centred on its box). Both readers give the pipeline's frame unless asked for
``cad_frame="file"``, the frame of the shipped weights' first two training stages.
"""
from __future__ import annotations

import os
import time
import zlib
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.cad_df import DF_DIM, cad_to_df_grid, cached_distance_field
from ..core.categories import benchmark_class
from ..core.datasets import Dataset
from ..core.fileio import atomic_output, write_json
from ..core.geometry import symmetry_order, transform_points
from ..core.meshes import cad_box, load_cad_mesh
from ..core.pipeline import load_cad_model
from ..core.progress import Progress
from ..core.scan_sdf import ScanSDF, load_dataset_scan_sdf
from ..core.threads import imap_in_threads

CROP = 63
PADDED = 64
HEATMAP_SIGMA = 2.0
QUANT = 127.0
KINDS = ("annotated", "augmented", "random_negative", "other_class_negative")


@dataclass
class SampleSettings:
    augment: int = 4            # augmented positives per annotated keypoint (the paper used 10)
    max_surface_distance: float = 0.03
    seed: int = 0


# --------------------------------------------------------------------------- pieces
def scan_crop(scan: ScanSDF, centre: np.ndarray) -> np.ndarray:
    """(64, 64, 64) float32: the 63^3 SDF window centred on the voxel nearest ``centre``, one
    unknown plane added at the high end of each axis; space outside the scan is unknown."""
    c = np.round(scan.world_to_grid(np.asarray(centre, dtype=np.float64)[None])[0]).astype(int)
    out = np.full((PADDED,) * 3, -scan.truncation, dtype=np.float32)
    lo = c - CROP // 2
    src = [slice(max(lo[a], 0), min(lo[a] + CROP, scan.shape[a])) for a in range(3)]
    dst = [slice(s.start - lo[a], s.stop - lo[a]) for a, s in enumerate(src)]
    if all(s.stop > s.start for s in src):
        out[tuple(dst)] = scan.sdf[tuple(src)]
    return out


def symmetric_copies(point_cad: np.ndarray, sym: str, centre_cad: np.ndarray) -> np.ndarray:
    """(m, 3) the point turned about the vertical axis through the CAD box centre by 2 pi i / m."""
    m = symmetry_order(sym)
    angles = 2 * np.pi * np.arange(m) / m
    x, z = point_cad[0] - centre_cad[0], point_cad[2] - centre_cad[2]
    c, s = np.cos(angles), np.sin(angles)
    return np.stack([c * x + s * z + centre_cad[0], np.full(m, point_cad[1]), -s * x + c * z + centre_cad[2]], 1)


_GRID = np.indices((DF_DIM,) * 3).astype(np.float32)


def heatmap_target(point_cad: np.ndarray, sym: str, centre_cad: np.ndarray, sigma: float = HEATMAP_SIGMA) -> np.ndarray:
    """(32, 32, 32) float32 in [0, 1]: Gaussians at the point and its symmetric copies in the DF grid."""
    heat = np.zeros((DF_DIM,) * 3, dtype=np.float32)
    for p in cad_to_df_grid(symmetric_copies(point_cad, sym, centre_cad)):
        d2 = sum((_GRID[a] - np.float32(p[a])) ** 2 for a in range(3))
        np.maximum(heat, np.exp(-d2 / np.float32(2 * sigma * sigma)), out=heat)
    return heat


# Where a stretched model must stay: the DF grid's box [-0.5, 0.5]^3 in voxel coordinates.
_BOX_LOW, _BOX_HIGH = 0.5, DF_DIM - 1.5


def draw_stretch(rng: np.random.Generator, limit: float, centre_cad: np.ndarray, surface_low: np.ndarray,
                 surface_high: np.ndarray, sym: str) -> np.ndarray:
    """Per-axis stretch factors for a CAD model, log-uniform in [1 / (1 + limit), 1 + limit],
    capped so the stretched surface stays in the DF box, with x and z equal for models whose
    symmetry turns by less than 180 degrees (a stretch along one would break it).
    ``surface_low`` / ``surface_high``: the model's surface extent in DF voxel coordinates."""
    factors = np.exp(rng.uniform(-np.log1p(limit), np.log1p(limit), 3))
    c = cad_to_df_grid(np.asarray(centre_cad)[None])[0]
    room = np.minimum((_BOX_HIGH - c) / np.maximum(surface_high - c, 1e-6),
                      (c - _BOX_LOW) / np.maximum(c - surface_low, 1e-6))
    factors = np.minimum(factors, np.maximum(room, 1.0))
    if symmetry_order(sym) > 2:
        factors[0] = factors[2] = min(factors[0], factors[2])
    return factors


def stretch_cad(df: np.ndarray, kp_cad: np.ndarray, scale: np.ndarray, centre_cad: np.ndarray,
                factors: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A sample as it would be for the CAD model stretched by ``factors`` about its box centre:
    (its 32^3 DF, the corresponding CAD point, the scale that puts it where the original was).

    The scan is unchanged, since the stretched model, scaled by ``scale / factors``, is the same
    object in the room. Training on such copies shows the network more shapes than the library
    has: unseen CAD models differ from seen ones largely in proportions. The DF is resampled and
    its distances multiplied by the factors' geometric mean: exact on the surface, approximate
    away from it."""
    from scipy.ndimage import affine_transform

    c = cad_to_df_grid(np.asarray(centre_cad)[None])[0]
    inverse = 1.0 / np.asarray(factors, dtype=np.float64)
    resampled = affine_transform(df, inverse, offset=c - inverse * c, order=1, mode="nearest")
    stretched = (resampled * np.prod(factors) ** (1 / 3)).astype(np.float32)
    return stretched, centre_cad + factors * (kp_cad - centre_cad), (scale / factors).astype(np.float32)


CAD_FRAMES = ("centred", "file")


def _frame_of(cads: np.lib.npyio.NpzFile, folder: Path, cad_frame: str) -> tuple:
    """(fields, to_cad) of a folder's models in ``cad_frame``: to_cad (n, 4, 4) takes the
    samples' stored CAD points into the fields' frame (the identity for the file frame)."""
    if cad_frame not in CAD_FRAMES:
        raise ValueError(f"unknown CAD frame {cad_frame!r}: use one of {', '.join(CAD_FRAMES)}")
    n = len(cads["keys"])
    if cad_frame == "file":
        return cads["dfs"], np.broadcast_to(np.eye(4), (n, 4, 4))
    if "centred_dfs" not in cads.files:
        raise ValueError(f"{folder}: made before samples held the centred CAD fields the pipeline uses; "
                         "make it again with 'scan2cad samples', or read it with the file frame")
    return cads["centred_dfs"], cads["to_cad"].astype(np.float64)


def _map_points(to_cad: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(n, 3) CAD points, each mapped by its own model's ``to_cad`` (n, 4, 4)."""
    return np.einsum("nij,nj->ni", to_cad[:, :3, :3], points) + to_cad[:, :3, 3]


def _map_scales(to_cad: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """(n, 3) ground-truth scales of models mapped by ``to_cad``: a model the map makes
    smaller is placed with a larger scale."""
    return scales / np.linalg.norm(to_cad[:, :3, :3], axis=1)


def quantise(crop: np.ndarray, truncation: float) -> np.ndarray:
    return np.round(np.clip(crop / truncation, -1, 1) * QUANT).astype(np.int8)


def dequantise(codes: np.ndarray, truncation: float) -> np.ndarray:
    return codes.astype(np.float32) * np.float32(truncation / QUANT)


def _compress_distinct(crops: np.ndarray) -> tuple[np.ndarray, list[bytes]]:
    """Each crop's index among the distinct ones, and those zlib-compressed (level 1) in
    first-seen order. A keypoint's crop is shared by its positive and negative pairs."""
    distinct: dict[bytes, int] = {}
    crop_index = np.array([distinct.setdefault(c.tobytes(), len(distinct)) for c in crops], dtype=np.int32)
    return crop_index, [zlib.compress(raw, 1) for raw in distinct]


def _pack_crops(crops: np.ndarray) -> dict[str, np.ndarray]:
    """A shard's crops as stored: the distinct ones concatenated (``crop_bytes``, ``crop_ends``)
    and each sample's index among them (``crop_index``)."""
    crop_index, packed = _compress_distinct(crops)
    return {"crop_index": crop_index, "crop_bytes": np.frombuffer(b"".join(packed), dtype=np.uint8),
            "crop_ends": np.cumsum([len(b) for b in packed], dtype=np.int64)}


# --------------------------------------------------------------------------- one scan
@dataclass
class CadInfo:
    key: str
    catid: str
    sym: str
    centre: np.ndarray
    surface: np.ndarray   # (K, 3) surface samples in the raw CAD frame


def _scan_samples(dataset_root: str, id_scan: str, cads: dict[str, CadInfo], pool_keys: list[str],
                  settings: SampleSettings, index: int) -> dict:
    """Every sample of one scan, as arrays."""
    data = Dataset(dataset_root)
    annotation = data.annotation(id_scan)
    scan = load_dataset_scan_sdf(data, id_scan)
    rng = np.random.default_rng([settings.seed, index])
    rows = []  # (centre, key, kp_cad or None, scale or None, label, kind)

    for m in annotation.models:
        cad = cads[m.key]
        M = annotation.cad_to_scan(m)
        to_cad = np.linalg.inv(M)
        scale = np.linalg.norm(M[:3, :3], axis=0)
        kp_scan, kp_cad_scan = annotation.keypoints_in_scan(m)
        for ps, pc in zip(kp_scan, kp_cad_scan):
            rows.append((ps, m.key, transform_points(to_cad, pc[None])[0], scale, 1, 0))
        # Augmented positives: CAD surface points that land on the observed scan surface.
        wanted = settings.augment * len(kp_scan)
        if wanted:
            cand = cad.surface[rng.choice(len(cad.surface), size=min(len(cad.surface), 8 * wanted), replace=False)]
            in_scan = transform_points(M, cand)
            value, known = scan.sample(in_scan)
            ok = np.flatnonzero(known & (np.abs(value) <= settings.max_surface_distance))[:wanted]
            rows += [(in_scan[i], m.key, cand[i], scale, 1, 1) for i in ok]
    n_pos = len(rows)
    surface = scan.surface_voxels()
    annotated_points = [(ps, m.catid) for m in annotation.models for ps in annotation.keypoints_in_scan(m)[0]]
    # Negatives (1): random observed surface voxels with random CAD models.
    if len(surface) and pool_keys:
        for i in rng.choice(len(surface), size=n_pos, replace=len(surface) < n_pos):
            rows.append((scan.grid_to_world(surface[i][None])[0], pool_keys[rng.integers(len(pool_keys))], None, None, 0, 2))
    # Negatives (2): annotated keypoints with a model of another class.
    if annotated_points:
        classes = {benchmark_class(cads[k].catid) for k in pool_keys}
        other_class = {c: [k for k in pool_keys if benchmark_class(cads[k].catid) != c] for c in classes}
        for _ in range(n_pos):
            point, catid = annotated_points[rng.integers(len(annotated_points))]
            others = other_class.get(benchmark_class(catid), pool_keys)
            if others:
                rows.append((point, others[rng.integers(len(others))], None, None, 0, 3))

    n = len(rows)
    crops = np.empty((n, PADDED, PADDED, PADDED), dtype=np.int8)
    for i, row in enumerate(rows):
        crops[i] = quantise(scan_crop(scan, row[0]), scan.truncation)
    nan3 = np.full(3, np.nan)
    return {
        **_pack_crops(crops),
        "centre": np.array([r[0] for r in rows], dtype=np.float32).reshape(n, 3),
        "cad_key": np.array([r[1] for r in rows]),
        "kp_cad": np.array([r[2] if r[2] is not None else nan3 for r in rows], dtype=np.float32).reshape(n, 3),
        "scale": np.array([r[3] if r[3] is not None else nan3 for r in rows], dtype=np.float32).reshape(n, 3),
        "label": np.array([r[4] for r in rows], dtype=np.int8),
        "kind": np.array([r[5] for r in rows], dtype=np.int8),
        "truncation": np.float32(scan.truncation),
    }


def _prepare_cad(job: tuple[str, str, str, str | Path | None]) -> tuple[CadInfo, np.ndarray, np.ndarray, np.ndarray]:
    """One model of the pool: its surface samples and its field in both frames (module docstring)."""
    import trimesh

    key, path, sym, cache_dir = job
    catid, id_cad = key.split("_", 1)
    mesh = load_cad_mesh(path)
    centre, _ = cad_box(mesh.vertices)
    surface = trimesh.sample.sample_surface(trimesh.Trimesh(mesh.vertices, mesh.faces, process=False), 4000, seed=0)[0]
    # The field the pipeline feeds the network, from the pipeline's own loader.
    in_cad = load_cad_model(path, catid, id_cad, cache_dir=cache_dir)
    return (CadInfo(key, catid, sym, centre, surface), cached_distance_field(path, cache_dir, cad_mesh=mesh),
            in_cad.df, in_cad.to_cad)


_WORKER: dict = {}


def _init(cads, pool_keys, settings):
    _WORKER.update(cads=cads, pool_keys=pool_keys, settings=settings)


def _write_scan(dataset_root: str, out: str, id_scan: str, index: int) -> dict:
    started = time.perf_counter()
    arrays = _scan_samples(dataset_root, id_scan, _WORKER["cads"], _WORKER["pool_keys"], _WORKER["settings"], index)
    path = Path(out) / f"{id_scan}.npz"
    with atomic_output(path, "wb") as f:
        np.savez(f, **arrays)  # the crops are compressed already, the rest is small
    return {"id_scan": id_scan, "samples": int(len(arrays["label"])), "bytes": path.stat().st_size,
            "kinds": np.bincount(arrays["kind"], minlength=len(KINDS)).tolist(),
            "seconds": time.perf_counter() - started}


# --------------------------------------------------------------------------- the set
def make_samples(dataset_root: str | Path, out: str | Path, scan_ids: list[str], settings: SampleSettings = SampleSettings(),
                 workers: int | None = None, progress: bool = True, cache_dir: str | Path | None = None) -> dict:
    """Write one shard per scan and ``cads.npz``; returns the report (also ``report.json``)."""
    started = time.perf_counter()
    data = Dataset(dataset_root)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    annotations = data.annotations()
    missing = [i for i in scan_ids if i not in annotations]
    if missing:
        raise KeyError(f"scans not annotated in {data.annotations_path}: {', '.join(missing[:5])}")
    # The CAD pool: the models of these scans plus the rest of the library in the same split,
    # so negatives also meet models that appear in no scan.
    library = data.library()
    used = {m.key for i in scan_ids for m in annotations[i].models}
    info = _library_info(data)
    splits = {info[k][0] for k in used if k in info}
    pool = sorted(used | {e.key for e in library.entries() if e.key in info and info[e.key][0] in splits})
    sym_of = {k: v[1] for k, v in info.items()} | {m.key: m.sym for s in annotations.values() for m in s.models}
    workers = max(1, workers or os.cpu_count() or 1)
    jobs = [(key, str(library.get(*key.split("_", 1)).path), sym_of.get(key, "__SYM_NONE"), cache_dir) for key in pool]
    # Two distance fields per model when the cache is empty: a minute or more of one core per set.
    if workers == 1 or len(jobs) <= 1:
        prepared = [_prepare_cad(job) for job in jobs]
    else:
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs))) as ex:
            prepared = list(ex.map(_prepare_cad, jobs, chunksize=4))
    cads = {info.key: info for info, _, _, _ in prepared}
    dfs, centred_dfs, to_cads = ([p[i] for p in prepared] for i in (1, 2, 3))
    with atomic_output(out / "cads.npz", "wb") as f:
        np.savez_compressed(f, keys=np.array(pool), dfs=np.stack(dfs).astype(np.float16),
                            syms=np.array([cads[k].sym for k in pool]),
                            centres=np.stack([cads[k].centre for k in pool]).astype(np.float32),
                            centred_dfs=np.stack(centred_dfs).astype(np.float16), to_cad=np.stack(to_cads))

    bar = Progress(len(scan_ids), "samples") if progress else None
    results = []
    workers = max(1, min(workers, len(scan_ids)))
    if workers == 1:
        _init(cads, pool, settings)
        for i, id_scan in enumerate(scan_ids):
            results.append(_write_scan(str(dataset_root), str(out), id_scan, i))
            if bar:
                bar.update(note=f"{id_scan}: {results[-1]['samples']} samples")
    else:
        with ProcessPoolExecutor(max_workers=workers, initializer=_init, initargs=(cads, pool, settings)) as ex:
            futures = [ex.submit(_write_scan, str(dataset_root), str(out), s, i) for i, s in enumerate(scan_ids)]
            for f in futures:
                results.append(f.result())
                if bar:
                    bar.update(note=f"{results[-1]['id_scan']}: {results[-1]['samples']} samples")
    seconds = time.perf_counter() - started
    total = sum(r["samples"] for r in results)
    report = {"scans": len(scan_ids), "samples": total, "cad_models": len(pool),
              "by_kind": {k: int(sum(r["kinds"][i] for r in results)) for i, k in enumerate(KINDS)},
              "bytes_per_sample": sum(r["bytes"] for r in results) / max(total, 1),
              "cads_bytes": (out / "cads.npz").stat().st_size,
              "seconds": seconds, "samples_per_second": total / seconds, "workers": workers,
              "settings": settings.__dict__, "shards": results}
    write_json(out / "report.json", report, indent=1)
    return report


def _library_info(data: Dataset) -> dict[str, tuple[str, str]]:
    """Model key -> (split, symmetry) from a synthetic dataset's library.json, when it has one."""
    import json

    path = data.root / "library.json"
    if not path.is_file():
        return {}
    return {f"{r['catid_cad']}_{r['id_cad']}": (r["split"], r["sym"]) for r in json.loads(path.read_text())}


# --------------------------------------------------------------------------- reading back
def _distinct_crops(shard: np.lib.npyio.NpzFile) -> tuple[np.ndarray, list[bytes]]:
    """Each sample's index among the shard's distinct crops, and those crops as stored."""
    if "crops" in shard.files:  # the layout before: every sample's crop, the array deflated whole
        return _compress_distinct(shard["crops"])
    data, ends = shard["crop_bytes"].tobytes(), shard["crop_ends"]
    starts = np.concatenate([[0], ends[:-1]])
    return shard["crop_index"], [data[a:b] for a, b in zip(starts, ends)]


def _unpack_crop(packed: bytes) -> np.ndarray:
    return np.frombuffer(zlib.decompress(packed), dtype=np.int8).reshape((PADDED,) * 3)


def _read_shard(path: Path) -> tuple[np.ndarray, list[bytes], dict, float]:
    """A shard's distinct crops, zlib-compressed (level 1) in first-seen order, each sample's
    index among them, its other fields and its truncation."""
    with np.load(path) as z:
        crop_of, packed = _distinct_crops(z)
        fields = {k: z[k] for k in ("cad_key", "kp_cad", "scale", "label", "kind")}
        return crop_of, packed, fields, float(z["truncation"])


class SampleStore:
    """Every sample of one or several samples folders held in memory, so training can draw
    batches uniformly from all scans (and all CAD libraries) at once. A stream that reads a few
    shards at a time sees one handful of scans for hundreds of steps, and the network then
    fits those scans instead of the task (measured: losses rising and falling with that period).

    Each distinct crop is kept once, zlib-compressed (level 1): about 50 KiB where the raw int8
    crop takes 256 KiB, and a keypoint's crop is shared by its positive and negative pairs. So
    a 60-scene dataset's 41,421 training samples take 1.35 GiB instead of 10.1, and a crop
    decompresses in under a millisecond, in the prefetch thread. The shards hold the crops that
    way, so loading one is copying its bytes (``docs/BENCHMARKS.md``: 0.03 times the time of
    inflating every sample's crop and deflating the distinct ones, as shards were read before)."""

    def __init__(self, folders: str | Path | Sequence[str | Path], max_gib: float = 16.0, progress: bool = False,
                 cad_frame: str = "centred"):
        folders = [Path(folders)] if isinstance(folders, (str, Path)) else [Path(f) for f in folders]
        if not folders:
            raise ValueError("no samples folder given")
        self.keys: list[str] = []
        dfs, self.syms, centres, to_cads = [], [], [], []
        index: dict[str, int] = {}
        shards = []
        for folder in folders:
            if not (folder / "cads.npz").is_file():
                raise FileNotFoundError(f"{folder}: not a samples folder (no cads.npz); make one with 'scan2cad samples'")
            with np.load(folder / "cads.npz") as c:
                fields, to_cad = _frame_of(c, folder, cad_frame)
                centres_in_frame = _map_points(to_cad, c["centres"].astype(np.float64))
                for key, df, sym, centre, m in zip(c["keys"], fields, c["syms"], centres_in_frame, to_cad):
                    key = str(key)
                    if key in index:  # the same model in two folders (two sample sets of one dataset)
                        if not np.allclose(dfs[index[key]], df, atol=1e-3):
                            raise ValueError(f"{folder}: CAD model {key} has another distance field than in an "
                                             "earlier folder; these sample sets come from different libraries "
                                             "that reuse an id")
                        continue
                    index[key] = len(self.keys)
                    self.keys.append(key)
                    dfs.append(df.astype(np.float32))
                    self.syms.append(str(sym))
                    centres.append(centre)
                    to_cads.append(m)
            found = sorted(p for p in folder.glob("*.npz") if p.name != "cads.npz")
            if not found:
                raise FileNotFoundError(f"{folder}: no sample shards")
            shards += found
        self.dfs, self.centres = np.stack(dfs), np.stack(centres)
        self._crops: list[bytes] = []
        held = 0
        bar = Progress(len(shards), "load samples") if progress else None
        parts: dict[str, list] = {k: [] for k in ("crop_index", "cad", "kp_cad", "scale", "label", "kind", "truncation")}
        # Shards are read by the stage's threads at once (zlib releases the GIL), a few ahead, and taken
        # in order, so the crops are numbered as one reader would number them.
        for crop_of, packed, fields, truncation in imap_in_threads(_read_shard, shards):
            parts["crop_index"].append(crop_of + len(self._crops))
            self._crops += packed
            held += sum(len(p) for p in packed)
            if held / 2 ** 30 > max_gib:
                raise MemoryError(f"the samples need more than {max_gib} GiB in memory; "
                                  "train on fewer scans or folders, or raise the limit")
            parts["cad"].append(np.array([index[str(k)] for k in fields.pop("cad_key")], dtype=np.int32))
            for k, v in fields.items():
                parts[k].append(v)
            parts["truncation"].append(np.full(len(crop_of), truncation, dtype=np.float32))
            if bar:
                bar.update(note=f"{held / 2 ** 30:.2f} GiB held")
        for k, v in parts.items():
            setattr(self, k, np.concatenate(v))
        # Kept in float64, as iterate_samples computes them, so both give the very same targets.
        sample_to_cad = np.stack(to_cads)[self.cad]
        self.kp_cad = _map_points(sample_to_cad, self.kp_cad.astype(np.float64))
        self.scale = _map_scales(sample_to_cad, self.scale).astype(np.float32)
        self.held_bytes = held
        self._extents: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.label)

    def crop(self, i: int) -> np.ndarray:
        """Sample ``i``'s scan crop as stored (int8, 64^3)."""
        return _unpack_crop(self._crops[self.crop_index[i]])

    def surface_extent(self, c: int) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) DF voxel coordinates of CAD model ``c``'s surface (voxels within one of it)."""
        if c not in self._extents:
            near = np.argwhere(self.dfs[c] < 1.0)
            self._extents[c] = (near.min(0), near.max(0)) if len(near) else (np.full(3, 15.5), np.full(3, 15.5))
        return self._extents[c]

    def sample(self, i: int, symmetric: bool = True, stretch: np.ndarray | None = None) -> dict:
        """Sample ``i`` as float arrays, like :func:`iterate_samples` yields them; with ``stretch``
        (per-axis factors), for its CAD model stretched by them (:func:`stretch_cad`)."""
        c, label = int(self.cad[i]), int(self.label[i])
        sym = self.syms[c] if symmetric else "__SYM_NONE"
        df, kp_cad, scale = self.dfs[c], self.kp_cad[i].astype(np.float64), np.nan_to_num(self.scale[i])
        if stretch is not None:
            df, kp_cad, scale = stretch_cad(df, kp_cad, scale, self.centres[c], stretch)
        heat = (heatmap_target(kp_cad, sym, self.centres[c]) if label
                else np.zeros((DF_DIM,) * 3, dtype=np.float32))
        return {"scan": dequantise(self.crop(i), float(self.truncation[i])), "cad": df, "heatmap": heat,
                "scale": scale, "label": label, "kind": int(self.kind[i]), "cad_key": self.keys[c]}


def iterate_samples(folder: str | Path, shuffle: bool = True, seed: int = 0, buffer_shards: int = 4,
                    kinds: tuple[int, ...] | None = None, symmetric: bool = True, cad_frame: str = "centred"):
    """Stream samples as dicts of float arrays: scan (64^3, metres), cad (32^3, voxel units),
    heatmap (32^3), scale (3,), label, kind, cad_key and sym (the model's symmetry tag). Shards
    are read a few at a time (little memory; for evaluation, where order does not matter;
    training draws from a :class:`SampleStore`).
    ``symmetric=False`` leaves the symmetric copies out of the heatmap targets (an ablation)."""
    folder = Path(folder)
    with np.load(folder / "cads.npz") as c:
        keys = list(c["keys"])
        fields, to_cad = _frame_of(c, folder, cad_frame)
        dfs, syms = fields.astype(np.float32), list(c["syms"])
        centres = _map_points(to_cad, c["centres"].astype(np.float64))
    index = {k: i for i, k in enumerate(keys)}
    shards = sorted(p for p in folder.glob("*.npz") if p.name != "cads.npz")
    rng = np.random.default_rng(seed)
    if shuffle:
        shards = [shards[i] for i in rng.permutation(len(shards))]
    for start in range(0, len(shards), buffer_shards):
        loaded = []
        for path in shards[start:start + buffer_shards]:
            with np.load(path) as z:
                d = {k: z[k] for k in z.files if k not in ("crop_index", "crop_bytes", "crop_ends")}
                if "crops" not in d:
                    d["crop_of"], d["packed"] = _distinct_crops(z)
                loaded.append(d)
        order = [(s, i) for s, d in enumerate(loaded) for i in range(len(d["label"]))]
        if shuffle:
            order = [order[j] for j in rng.permutation(len(order))]
        for s, i in order:
            d = loaded[s]
            if kinds is not None and int(d["kind"][i]) not in kinds:
                continue
            c = index[str(d["cad_key"][i])]
            label = int(d["label"][i])
            sym = syms[c] if symmetric else "__SYM_NONE"
            kp_cad = _map_points(to_cad[c][None], d["kp_cad"][i][None].astype(np.float64))[0]
            scale = _map_scales(to_cad[c][None], d["scale"][i][None])[0]
            heat = (heatmap_target(kp_cad, sym, centres[c]) if label
                    else np.zeros((DF_DIM,) * 3, dtype=np.float32))
            crop = d["crops"][i] if "crops" in d else _unpack_crop(d["packed"][d["crop_of"][i]])
            yield {"scan": dequantise(crop, float(d["truncation"])), "cad": dfs[c], "heatmap": heat,
                   "scale": np.nan_to_num(scale).astype(np.float32), "label": label, "kind": int(d["kind"][i]),
                   "cad_key": keys[c], "sym": syms[c]}
