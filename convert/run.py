"""``scan2cad batch``: every scan of a folder (or list) to its outputs, here or on Ray.

- Here (no ``--ray``): one worker in this process, or ``--workers N`` processes sharing the
  machine's cores; each loads the network once.
- On Ray (``--ray local|auto|ADDRESS``): an actor per worker, each declaring its CPUs and
  memory, the network loaded once per actor, the CAD distance fields computed once here and
  handed to every actor through Ray's object store. A worker that dies in the middle of a
  scan is restarted and the scan retried by Ray (``max_restarts``, ``max_task_retries``);
  when the retries are spent the scan is recorded as failed and the others go on.
- Either way: scans whose outputs are complete are skipped (a rerun resumes), a scan that
  fails is recorded with its error, progress shows scans done and throughput, and
  ``OUT/summary.csv`` lists every scan (scan, objects, seconds, status, error).
"""
from __future__ import annotations

import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from ..core.fileio import load_json
from ..core.pipeline import CadModel, PipelineSettings
from ..core.progress import Progress
from .scans import ScanTask, is_complete, output_paths, write_summary
from .worker import Converter


def run_batch(tasks: list[ScanTask], cads: list[CadModel], out: str | Path, weights: str | None = None,
              settings: PipelineSettings | None = None, workers: int | None = None, ray_address: str | None = None,
              glb: str = "auto", worker_memory_gb: float = 3.0, retries: int = 2, progress: bool = True) -> dict:
    if not cads:
        raise ValueError("no CAD models to align: give at least one")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = {t.name: _finished_row(out, t) for t in tasks if is_complete(out, t.name)}
    todo = [t for t in tasks if t.name not in rows]
    bar = Progress(len(todo), "batch") if progress and todo else None
    started = time.perf_counter()

    def record(row: dict) -> None:
        rows[row["scan"]] = row
        if bar:
            done = sum(r["status"] != "skipped" for r in rows.values())
            rate = 3600 * done / max(time.perf_counter() - started, 1e-9)
            bar.update(note=f"{row['scan']}: {row['status']}, {row['objects']} placed, {rate:.0f} scans/h")

    if todo and ray_address:
        _run_on_ray(todo, cads, out, weights, settings, workers, ray_address, glb, worker_memory_gb, retries, record)
    elif todo:
        _run_here(todo, cads, out, weights, settings, workers or 1, glb, record)
    seconds = time.perf_counter() - started
    ordered = [rows[t.name] for t in tasks]
    write_summary(out / "summary.csv", ordered)
    converted = sum(r["status"] == "ok" for r in ordered)
    return {"rows": ordered, "converted": converted, "failed": sum(r["status"] == "failed" for r in ordered),
            "skipped": len(tasks) - len(todo), "seconds": seconds,
            "scans_per_hour": 3600 * len(todo) / seconds if todo and seconds > 0 else None}


def _finished_row(out: Path, task: ScanTask) -> dict:
    result = load_json(output_paths(out, task.name)["json"])
    seconds = result.get("info", {}).get("batch_seconds", 0.0)
    return {"scan": task.name, "objects": len(result.get("alignments", [])), "seconds": round(seconds, 1),
            "status": "skipped", "error": "done by an earlier run"}


# --------------------------------------------------------------------------- this machine
_LOCAL: dict = {}


def _init_local(cads, weights, settings, threads, glb) -> None:
    _LOCAL["converter"] = Converter(cads, weights, settings, threads, glb)


def _convert_local(task: ScanTask, out: str) -> dict:
    return _LOCAL["converter"].convert(task, out)


def _run_here(todo, cads, out, weights, settings, workers, glb, record) -> None:
    if workers == 1:
        converter = Converter(cads, weights, settings, None, glb)
        for task in todo:
            record(converter.convert(task, str(out)))
        return
    import multiprocessing

    threads = max(1, (os.cpu_count() or 1) // workers)
    # Spawned, not forked: torch's thread pools and Blender do not survive a fork.
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_init_local,
                             initargs=(cads, weights, settings, threads, glb)) as pool:
        futures = {pool.submit(_convert_local, t, str(out)): t for t in todo}
        for future, task in futures.items():
            try:
                record(future.result())
            except Exception as e:  # the worker process died: without Ray there is no retry
                record({"scan": task.name, "objects": 0, "seconds": 0.0, "status": "failed",
                        "error": f"worker lost: {type(e).__name__}: {e}"})


# --------------------------------------------------------------------------- Ray
def connect_ray(address: str, num_cpus: int | None = None) -> bool:
    """Join Ray: ``local`` starts an instance on this machine, ``auto`` joins the cluster this
    machine is part of (or starts a local one when there is none), anything else is a
    cluster address (``HOST:6379`` or ``ray://HOST:10001``). True when this call connected."""
    import ray

    if ray.is_initialized():
        return False
    options = {"include_dashboard": False, "configure_logging": False}
    if address == "local":
        ray.init(num_cpus=num_cpus, **options)
    elif address == "auto":
        try:
            ray.init(address="auto", **options)
        except ConnectionError:
            ray.init(num_cpus=num_cpus, **options)
    else:
        ray.init(address=address, **options)
    return True


def _run_on_ray(todo, cads, out, weights, settings, workers, address, glb, memory_gb, retries, record) -> None:
    import ray
    from ray.exceptions import RayError

    connected = connect_ray(address)
    try:
        cpus = int(ray.cluster_resources().get("CPU", 1))
        count = max(1, min(workers or cpus, len(todo)))
        per_worker = max(1, cpus // count)
        actor_class = ray.remote(Converter).options(num_cpus=per_worker, memory=int(memory_gb * 2 ** 30),
                                                     max_restarts=retries, max_task_retries=retries)
        cads_ref = ray.put(cads)  # the distance fields go to the object store once, for every actor

        def new_actor():
            return actor_class.remote(cads_ref, weights, settings, per_worker, glb)

        queue, running = list(todo), {}

        def submit(actor) -> None:
            task = queue.pop(0)
            running[actor.convert.remote(task, str(out))] = (actor, task)

        for actor in [new_actor() for _ in range(count)]:
            if queue:
                submit(actor)
        while running:
            (ref,), _ = ray.wait(list(running), num_returns=1)
            actor, task = running.pop(ref)
            try:
                row = ray.get(ref)
            except RayError as e:  # Ray's retries are spent: record the scan, replace the worker
                row = {"scan": task.name, "objects": 0, "seconds": 0.0, "status": "failed",
                       "error": f"worker lost after {retries} retries: {type(e).__name__}: {str(e).splitlines()[0]}"}
                ray.kill(actor)
                actor = new_actor()
            record(row)
            if queue:
                submit(actor)
    finally:
        if connected:
            ray.shutdown()
