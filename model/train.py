"""Training the correspondence network: ``scan2cad train --data SAMPLES --out RUN_DIR``.

- Data: the shards of one or several ``scan2cad samples`` folders (``--data A B``), all held in
  memory and drawn from uniformly (each epoch a seeded permutation), with the scan crop turned
  by a random multiple of 90 degrees about the vertical axis (an exact grid rotation; targets in
  CAD space do not change).
  ``--positives N`` instead fills each batch with N positive samples and the rest negatives.
  ``--stretch R`` gives half the samples a CAD model stretched per axis by up to 1 + R (the scan
  unchanged, the target point and scale moved with the stretch), for more shapes than the library has.
- Optimiser: AdamW, learning rate 1e-3 halved at 50 % and 75 % of the steps (a step schedule as
  in the paper). The paper's SGD (momentum 0.9, lr 0.01) is ``--optimizer sgd``; in the few
  thousand steps a CPU session affords, Adam reaches a far lower loss.
- CAD encoder pre-training: an auto-encoder on the distance fields of the samples' CAD models
  before the main training (``--pretrain-steps``), its first blocks then fixed
  (``--freeze-pretrained N``: 1 or 3 of its 3 blocks, the paper's "PT (1/3 fix)" and "(3/3 fix)").
- Checkpoints every ``--checkpoint-every`` steps and at the end (``checkpoint.pt``); a rerun with
  the same ``--out`` resumes where it stopped. Logs: ``train_log.csv``, ``val_log.csv`` (with the
  F1 over the samples of models without symmetry and the F1 over the positives' heatmaps alone
  beside the pooled one) and ``curves.png``; the final weights ``weights.pt``. Seeded: the same
  command gives the same run.
- ``--positive-level L``: the heatmap BCE weighs the target voxels above L 64 times (the paper's
  w(x); default 0.05, the first two stages' of the shipped weights; their third: 0.12). A higher
  level weighs a smaller ball around each keypoint and gives larger predicted blobs: more
  recall, less precision (measured in model/README.md).
- ``--dice W`` adds W times a soft Dice term to the heatmap loss (one minus the soft F1 of the
  sharpened sigmoid against the target voxels the F1 counts; ``model/losses.py``); default 0.
- ``--decoder-only`` (with ``--init``) trains the heatmap decoder alone: the encoders, the
  bottleneck and the compatibility and scale heads, their BatchNorm statistics too, stay as the
  weights gave them, so a heatmap loss can be changed without moving the compatibility scores
  that pruning and its ranker were fit to (the shipped fourth stage, ``--dice 1``).
- ``--compile`` trains through torch.compile (a C++ compiler needed): a first-stage step about a
  fifth faster on a 2-core CPU, the same losses to rounding but not the same bits, so the
  shipped stages, made without it, are not remade with it.
- ``--device cuda`` trains on a GPU: the batches are made on the CPU and moved over, and a run
  begun there may resume on a CPU (the device is where a run computes, not how it trains). The
  shipped stages were trained on a CPU.
- ``--init WEIGHTS`` starts a new run from trained weights (a second stage with its own
  learning-rate schedule and a fresh optimiser) instead of from pre-training.
- ``--cad-frame``: the CAD fields as the pipeline feeds them, each model centred on its box
  (the default), or ``file``: where the files leave the models, as the shipped weights'
  first two stages were trained (``make weights``; the third reads them centred).
"""
from __future__ import annotations

import collections
import concurrent.futures
import csv
import functools
import json
import os
import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ..core.geometry import symmetry_order
from ..core.progress import Progress
from .losses import POSITIVE_LEVEL, LossSwitches, correspondence_loss
from .metrics import CorrespondenceMetrics
from .network import CONFIGS, CadDecoder, CorrespondenceNet
from .samples import SampleStore, draw_stretch, iterate_samples
from .weights import checked_device, load_weights, save_weights


@dataclass
class TrainSettings:
    config: str = "small"
    steps: int = 3000
    batch: int = 16
    lr: float = 1e-3
    optimizer: str = "adamw"
    seed: int = 0
    pretrain_steps: int = 300
    freeze_pretrained: int = 0    # CAD encoder blocks (of 3) kept as pre-training left them
    positives: int | None = None  # positive samples a batch; None draws batches uniformly
    stretch: float = 0.0          # CAD models stretched per axis by up to 1 + stretch (half the samples)
    symmetry: bool = True         # ablation: False trains on targets without symmetric copies
    compat: bool = True
    scale: bool = True
    checkpoint_every: int = 250
    validate_every: int = 500
    val_samples: int = 600
    max_minutes: float | None = None
    init: str | None = None       # weights file to start from (a second stage): no pre-training, a fresh optimiser
    positive_level: float = POSITIVE_LEVEL  # heatmap target value above which the BCE weighs a voxel 64 times
    dice: float = 0.0             # weight of the soft Dice term in the heatmap loss (0: the paper's loss alone)
    decoder_only: bool = False    # train the heatmap decoder alone, the rest as --init gave it
    cad_frame: str = "centred"    # the CAD fields as the pipeline feeds them, or "file": where the files leave the models
    compile: bool = False         # train through torch.compile (needs a C++ compiler): faster steps, other rounding


# Settings that runs made before they existed ran with, where that differs from today's default.
_BEFORE_THE_SETTING = {"cad_frame": "file"}
# Settings that say when to stop, not how to train: a run stopped by its time budget goes on
# when rerun with a larger one, and ends where a run without the stop would.
_STOPPING_SETTINGS = ("max_minutes",)

def _outside_the_decoder(net: CorrespondenceNet) -> list[torch.nn.Module]:
    """What --decoder-only leaves as --init gave it: every part of the network but the heatmap
    decoder, so a part added to the network later is kept too rather than trained unnoticed."""
    return [module for name, module in net.named_children() if name != "decoder"]


def _fixed_parts(net: CorrespondenceNet, settings: TrainSettings) -> list[torch.nn.Module]:
    """The parts a run keeps as they start: all but the decoder (--decoder-only) or the CAD
    encoder's first pre-trained blocks (--freeze-pretrained)."""
    if settings.decoder_only:
        return _outside_the_decoder(net)
    return list(net.cad_encoder.layers[:settings.freeze_pretrained])


def _train_mode(net: CorrespondenceNet, settings: TrainSettings) -> None:
    """Training mode, but for the parts the run keeps fixed: in eval mode their BatchNorm
    layers neither update their statistics nor normalise by the batch's."""
    net.train()
    for module in _fixed_parts(net, settings):
        module.eval()


def _batches(store: SampleStore, batch: int, seed: int, rotate: bool, symmetry: bool, start_step: int = 0,
             positives: int | None = None, stretch: float = 0.0, workers: int = 1):
    """Endless batches as torch tensors, starting at batch ``start_step`` of the sequence (for
    resuming). Without ``positives`` every batch is drawn from all samples at once (each epoch
    its own seeded permutation); with it, each batch holds that many positive samples and fills
    the rest with negatives (see :func:`_balanced_plan`). With ``stretch``, each sample's CAD
    model is stretched with probability one half (negatives too, so a resampled field is no
    hint of a match). ``workers`` threads make batches ahead, in order: each batch is a function
    of its step alone, so any number of them gives the same sequence."""
    plan = (_balanced_plan(store.label, batch, positives, seed, start_step) if positives
            else _uniform_plan(len(store), batch, seed, start_step))
    make = functools.partial(_make_batch, store, seed, rotate, symmetry, stretch)
    steps = ((step, indices, turns) for step, (indices, turns) in enumerate(plan, start=start_step))
    if workers <= 1:
        for item in steps:
            yield make(*item)
        return
    # Unpacking the crops and resampling stretched fields is numpy and zlib work that releases
    # the GIL, so threads share it out (a GPU outruns one thread's batches).
    pool = concurrent.futures.ThreadPoolExecutor(workers, thread_name_prefix="batches")
    ahead: collections.deque = collections.deque()
    try:
        for item in steps:
            ahead.append(pool.submit(make, *item))
            if len(ahead) > 2 * workers:
                yield ahead.popleft().result()
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def _make_batch(store: SampleStore, seed: int, rotate: bool, symmetry: bool, stretch: float, step: int,
                indices: np.ndarray, turns: np.ndarray):
    """Batch ``step`` of the plan: its samples, stretched and turned by draws seeded by the step."""
    rng = np.random.default_rng([seed, step, 2])
    items = []
    for i, turn in zip(indices, turns):
        factors = None
        if stretch and rng.random() < 0.5:
            c = int(store.cad[i])
            factors = draw_stretch(rng, stretch, store.centres[c], *store.surface_extent(c), store.syms[c])
        s = store.sample(int(i), symmetric=symmetry, stretch=factors)
        scan = np.rot90(s["scan"], k=int(turn), axes=(0, 1)) if rotate else s["scan"]
        items.append((np.ascontiguousarray(scan), s["cad"], s["heatmap"], s["scale"], s["label"]))
    return stack_samples(items)


def _uniform_plan(n: int, batch: int, seed: int, step: int):
    """(sample indices, quarter turns) of each batch: seeded epochs over all samples."""
    per_epoch = n // batch
    while True:
        epoch, within = divmod(step, per_epoch)
        order = np.random.default_rng([seed, epoch]).permutation(n)
        turns = np.random.default_rng([seed, epoch, 1]).integers(4, size=n)
        for b in range(within, per_epoch):
            indices = order[b * batch:(b + 1) * batch]
            yield indices, turns[indices]
            step += 1


def _balanced_plan(labels: np.ndarray, batch: int, positives: int, seed: int, step: int):
    """(sample indices, quarter turns) of each batch with ``positives`` positive samples, each
    epoch one seeded pass over the positives; the negatives come from their own seeded passes.

    Why: only positives train the heatmap, the weakest output, and a uniform draw gives a third
    of a batch to them (two thirds of the samples are negatives, as in the paper's data)."""
    pos, neg = np.flatnonzero(labels > 0), np.flatnonzero(labels <= 0)
    fill = batch - positives
    if not 0 < positives <= min(batch, len(pos)) or len(neg) < fill:
        raise ValueError(f"{positives} positives a batch of {batch}: the samples hold {len(pos)} positives "
                         f"and {len(neg)} negatives")
    per_epoch = len(pos) // positives
    members = (pos, neg)

    @functools.lru_cache(maxsize=4)  # the current pass of each kind and the next
    def pass_order(kind: int, number: int) -> np.ndarray:
        return members[kind][np.random.default_rng([seed, kind, number]).permutation(len(members[kind]))]

    while True:
        epoch, b = divmod(step, per_epoch)
        chosen = list(pass_order(0, epoch)[b * positives:(b + 1) * positives])
        for j in range(step * fill, (step + 1) * fill):
            number, at = divmod(j, len(neg))
            chosen.append(pass_order(1, number)[at])
        yield np.array(chosen), np.random.default_rng([seed, step, 1]).integers(4, size=batch)
        step += 1


def _channels_last(grids: torch.Tensor) -> torch.Tensor:
    """(B, D, H, W) grids as (B, 1, D, H, W) in the channels-last layout the network was moved to."""
    return grids[:, None].contiguous(memory_format=torch.channels_last_3d)


def stack_samples(items):
    """A list of (scan, cad, heatmap, scale, label) samples as batched tensors."""
    scan, cad, heat, scale, label = zip(*items)
    return (torch.from_numpy(np.stack(scan)), torch.from_numpy(np.stack(cad)), torch.from_numpy(np.stack(heat)),
            torch.from_numpy(np.stack(scale).astype(np.float32)), torch.tensor(label, dtype=torch.float32))


def _prefetch(generator, depth: int = 3):
    """Prepare batches in a thread while the network computes (numpy releases the GIL)."""
    q: queue.Queue = queue.Queue(maxsize=depth)

    def work():
        for item in generator:
            q.put(item)

    threading.Thread(target=work, daemon=True).start()
    while True:
        yield q.get()


def validation_batches(folder: Path, count: int, batch: int = 32, cad_frame: str = "centred"):
    """Batches of (scan, cad, heatmap, scale, label, asymmetric): ``asymmetric`` marks the samples
    of CAD models without a rotation symmetry."""
    items, asymmetric = [], []
    for s in iterate_samples(folder, shuffle=True, seed=12345, cad_frame=cad_frame):
        items.append((s["scan"], s["cad"], s["heatmap"], s["scale"], s["label"]))
        asymmetric.append(symmetry_order(s["sym"]) == 1)
        if len(items) == count:
            break
    return [(*stack_samples(items[i:i + batch]), torch.tensor(asymmetric[i:i + batch]))
            for i in range(0, len(items), batch)]


@torch.no_grad()
def evaluate_batches(net: CorrespondenceNet, batches, compatibility: bool = True, scale: bool = True) -> dict:
    """The figures over validation batches; ``compatibility`` / ``scale``: whether those heads were
    trained. ``heatmap_f1_asymmetric`` is the F1 over the samples of models without symmetry:
    the pooled F1 counts voxels, and the rings of rotation-symmetric models' targets carry most
    of it, so it hides how well a point is found (model/README.md, "By symmetry tag")."""
    net.eval()
    metrics = CorrespondenceMetrics(compatibility, scale)
    asymmetric_metrics = CorrespondenceMetrics(compatibility, scale)
    device = next(net.parameters()).device
    for scan, cad, heat, scale, label, asymmetric in batches:
        out = {k: v.cpu() for k, v in net(scan.to(device), cad.to(device)).items()}
        metrics.add(out, heat, scale, label)
        if asymmetric.any():
            asymmetric_metrics.add_rows(out, heat, scale, label, asymmetric)
    return {**metrics.summary(), "heatmap_f1_asymmetric": asymmetric_metrics.summary()["heatmap_f1"]}


def pretrain_cad_encoder(net: CorrespondenceNet, distance_fields: np.ndarray, steps: int, seed: int, log=None) -> None:
    """Auto-encode the samples' CAD distance fields (MSE), so the CAD encoder starts from shape features."""
    dfs = torch.from_numpy(np.ascontiguousarray(distance_fields, dtype=np.float32))
    device = next(net.parameters()).device
    decoder = CadDecoder(net.config.cad_channels[2]).to(device)
    params = list(net.cad_encoder.parameters()) + list(decoder.parameters())
    opt = torch.optim.AdamW(params, lr=2e-3)
    gen = torch.Generator().manual_seed(seed)
    net.cad_encoder.train()
    for step in range(steps):
        idx = torch.randint(len(dfs), (min(32, len(dfs)),), generator=gen)
        df = dfs[idx].to(device)
        target = torch.clamp(df, 0, 4.0) / 4.0
        loss = torch.nn.functional.mse_loss(decoder(net.encode_cad(df))[:, 0], target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if log and (step + 1) % 100 == 0:
            log(f"pretrain step {step + 1}/{steps}: reconstruction MSE {loss.item():.4f}")


def _make_optimizer(net, settings: TrainSettings):
    params = [p for p in net.parameters() if p.requires_grad]
    if settings.optimizer == "sgd":
        return torch.optim.SGD(params, lr=settings.lr, momentum=0.9, weight_decay=1e-4)
    if settings.optimizer == "adamw":
        return torch.optim.AdamW(params, lr=settings.lr, weight_decay=1e-4)
    raise ValueError(f"unknown optimizer {settings.optimizer!r} (adamw or sgd)")


def _lr_at(step: int, settings: TrainSettings) -> float:
    return settings.lr * (0.5 ** ((step >= settings.steps // 2) + (step >= 3 * settings.steps // 4)))


def train(samples: str | Path | Sequence[str | Path], out: str | Path, settings: TrainSettings = TrainSettings(),
          val_samples: str | Path | None = None, progress: bool = True, device: str = "cpu") -> dict:
    """Train on the samples of one folder or of several (say, the rooms of several CAD
    libraries), drawn from together, on ``device`` (a torch device name)."""
    folders = [Path(samples)] if isinstance(samples, (str, Path)) else [Path(f) for f in samples]
    out = Path(out)
    if settings.config not in CONFIGS:
        raise ValueError(f"unknown network configuration {settings.config!r}; choose from {', '.join(CONFIGS)}")
    if settings.dice < 0:
        raise ValueError(f"Dice weight {settings.dice}: give 0 (none) or a positive weight")
    if not 0.0 <= settings.positive_level < 1.0:
        raise ValueError(f"positive level {settings.positive_level}: the heatmap targets lie in [0, 1], "
                         "so give a level from 0 up to (not including) 1")
    if settings.decoder_only and not settings.init:
        raise ValueError("--decoder-only trains the heatmap decoder of trained weights: give them with --init")
    if not 0 <= settings.freeze_pretrained <= 3:
        raise ValueError(f"--freeze-pretrained {settings.freeze_pretrained}: the CAD encoder has 3 blocks; give 0 to 3")
    if settings.freeze_pretrained and (settings.init or not settings.pretrain_steps):
        raise ValueError("--freeze-pretrained fixes the blocks that pre-training trained: it needs --pretrain-steps "
                         "above 0 and no --init")
    device = checked_device(device)
    if settings.compile:
        _check_compiler()
    checkpoint = out / "checkpoint.pt"
    # Checked before the samples load (minutes for several folders) and before the run folder
    # is made, so that a wrong --init fails at once and leaves no half-made run behind.
    start_from = _weights_to_start_from(settings) if settings.init and not checkpoint.is_file() else None
    store = SampleStore(folders, progress=progress, cad_frame=settings.cad_frame)
    if len(store) < settings.batch:
        raise ValueError(f"{', '.join(map(str, folders))}: {len(store)} samples, fewer than one batch of {settings.batch}")
    torch.manual_seed(settings.seed)
    np.random.seed(settings.seed)
    # Channels-last 3D tensors make the CPU convolutions (oneDNN) about a quarter faster.
    net = CorrespondenceNet(CONFIGS[settings.config]).to(device, memory_format=torch.channels_last_3d)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "train_log.csv"
    step = 0
    elapsed_before = 0.0

    def log(msg):
        with open(out / "train.log", "a") as f:
            f.write(msg + "\n")

    if checkpoint.is_file():
        state = torch.load(checkpoint, map_location="cpu", weights_only=True)
        # A run from before a setting existed ran with its default then.
        made_with = {**json.loads(json.dumps(asdict(TrainSettings()))), **_BEFORE_THE_SETTING, **state["settings"]}
        asked = json.loads(json.dumps(asdict(settings)))
        for key in _STOPPING_SETTINGS:
            del made_with[key], asked[key]
        if made_with != asked:
            raise ValueError(f"{checkpoint} was made with other settings; use another --out or the same settings")
        net.load_state_dict(state["model"])
        step, elapsed_before = int(state["step"]), float(state["elapsed"])
        log(f"resumed at step {step}")
    else:
        if start_from is not None:
            trained, steps = start_from
            net.load_state_dict(trained)
            log(f"started from {settings.init} ({steps} steps)")
        elif settings.pretrain_steps:
            pretrain_cad_encoder(net, store.dfs, settings.pretrain_steps, settings.seed, log)
    # Written on every start, so that after a resume with a larger budget it shows the one in force.
    (out / "settings.json").write_text(json.dumps(asdict(settings), indent=1))
    for module in _fixed_parts(net, settings):
        module.requires_grad_(False)
    opt = _make_optimizer(net, settings)
    if checkpoint.is_file():
        opt.load_state_dict(torch.load(checkpoint, map_location="cpu", weights_only=True)["optimizer"])
    switches = LossSwitches(compat=settings.compat, scale=settings.scale)
    val_folder = Path(val_samples) if val_samples else None
    val = validation_batches(val_folder, settings.val_samples, cad_frame=settings.cad_frame) if val_folder else None

    # Resuming starts the batch sequence where the checkpoint left it: the same batches as an
    # uninterrupted run would see next.
    # Only the training pass is compiled: validation and the saved weights use ``net`` itself,
    # whose parameters and BatchNorm statistics the compiled module shares.
    forward = torch.compile(net) if settings.compile else net
    stream = _prefetch(_batches(store, settings.batch, settings.seed, True, settings.symmetry, step,
                                 settings.positives, settings.stretch, _batch_workers(device)))
    bar = Progress(settings.steps - step, "train") if progress else None
    started = time.perf_counter()
    new_log = not log_path.is_file()
    with open(log_path, "a", newline="") as f:
        writer = csv.writer(f)
        if new_log:
            writer.writerow(["step", "lr", "loss", "heatmap", "compat", "scale", "seconds"])
        while step < settings.steps:
            _train_mode(net, settings)
            for group in opt.param_groups:
                group["lr"] = _lr_at(step, settings)
            scan, cad, heat, scale, label = (t.to(device) for t in next(stream))
            pred = forward(_channels_last(scan), _channels_last(cad), decode=label > 0.5)
            losses = correspondence_loss(pred, heat, scale, label, switches, settings.positive_level,
                                          settings.dice)
            opt.zero_grad()
            losses["total"].backward()
            opt.step()
            step += 1
            elapsed = elapsed_before + time.perf_counter() - started
            writer.writerow([step, _lr_at(step - 1, settings), *(f"{losses[k].item():.5f}" for k in
                                                                   ("total", "heatmap", "compat", "scale")), f"{elapsed:.1f}"])
            if bar and (step % 10 == 0 or step == settings.steps):
                bar.update(10 if step % 10 == 0 else step % 10, note=f"loss {losses['total'].item():.3f}")
            out_of_time = settings.max_minutes is not None and elapsed > 60 * settings.max_minutes
            if val and (step % settings.validate_every == 0 or step == settings.steps or out_of_time):
                figures = evaluate_batches(net, val, settings.compat, settings.scale)
                _append_val(out / "val_log.csv", step, figures)
                log(f"step {step}: {json.dumps(figures)}")
            if step % settings.checkpoint_every == 0 or step == settings.steps or out_of_time:
                f.flush()
                _save_checkpoint(checkpoint, net, opt, step, elapsed, settings)
            if out_of_time:
                log(f"stopped at step {step}: the {settings.max_minutes} minute budget is spent")
                break
    info = {"steps": step, "train_seconds": elapsed_before + time.perf_counter() - started,
            "settings": asdict(settings), "samples": [str(f) for f in folders], "device": str(device)}
    save_weights(out / "weights.pt", net, info)
    plot_curves(out)
    return info


def _batch_workers(device: torch.device) -> int:
    """Threads that make batches: on a CPU one, as the network's steps take the cores and last
    several times a batch's making (model/README.md); on a GPU, whose steps are far shorter,
    all but one of the cores, at most 8 (the batches are the same either way)."""
    return 1 if device.type == "cpu" else max(1, min(8, (os.cpu_count() or 1) - 1))


def _check_compiler() -> None:
    import shutil

    if not any(shutil.which(cc) for cc in ("g++", "c++", "clang++")):
        raise RuntimeError("--compile needs a C++ compiler on the PATH (torch.compile builds its CPU kernels "
                           "with one); install g++ or train without --compile")


def _weights_to_start_from(settings: TrainSettings) -> tuple[dict, object]:
    """The --init weights' tensors and step count, checked against this run's configuration."""
    trained, info = load_weights(settings.init)
    # The whole configuration, not its name: a changed 'small' would otherwise fail in
    # load_state_dict with a list of tensor shapes.
    if trained.config != CONFIGS[settings.config]:
        raise ValueError(f"{settings.init}: weights of the '{trained.config.name}' network as it was saved, "
                         f"not this run's '{settings.config}'")
    return trained.state_dict(), info.get("steps", "?")


VAL_LOG_KEYS = ["heatmap_f1", "heatmap_f1_asymmetric", "heatmap_f1_positives", "compat_ap", "compat_accuracy",
                "scale_error_percent"]


def _append_val(path: Path, step: int, figures: dict) -> None:
    new = not path.is_file()
    keys = VAL_LOG_KEYS
    if not new:  # a run resumed from before a column was added keeps its file's columns
        with open(path, newline="") as f:
            keys = next(csv.reader(f))[1:]
    with open(path, "a", newline="") as f:
        writer = csv.writer(f)
        if new:
            writer.writerow(["step", *keys])
        # A figure the ablation does not train (its head is untrained) is an empty cell.
        writer.writerow([step, *("" if figures[k] is None else figures[k] for k in keys)])


def _save_checkpoint(path: Path, net, opt, step: int, elapsed: float, settings: TrainSettings) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"model": net.state_dict(), "optimizer": opt.state_dict(), "step": step, "elapsed": elapsed,
                "settings": json.loads(json.dumps(asdict(settings)))}, tmp)
    tmp.replace(path)


def plot_curves(run: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log = run / "train_log.csv"
    if not log.is_file():
        return None
    rows = list(csv.DictReader(open(log)))
    if not rows:
        return None
    steps = np.array([int(r["step"]) for r in rows])
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), constrained_layout=True)
    window = max(1, len(rows) // 50)
    for key in ("loss", "heatmap", "compat", "scale"):
        values = np.array([float(r[key]) for r in rows])
        if not values.any():  # a loss the ablation switched off
            continue
        smooth = np.convolve(values, np.ones(window) / window, mode="valid")
        axes[0].plot(steps[window - 1:], smooth, label=key)
    axes[0].set_yscale("log")
    axes[0].set_xlabel("step")
    axes[0].set_title("training losses (moving average)")
    axes[0].legend()
    val = run / "val_log.csv"
    if val.is_file():
        vrows = list(csv.DictReader(open(val)))
        vs = [int(r["step"]) for r in vrows]
        axes[1].plot(vs, [float(r["heatmap_f1"]) for r in vrows], "o-", label="heatmap F1")
        if all(r.get("heatmap_f1_asymmetric") for r in vrows):
            axes[1].plot(vs, [float(r["heatmap_f1_asymmetric"]) for r in vrows], "o-",
                         label="heatmap F1, models without symmetry")
        if all(r.get("heatmap_f1_positives") for r in vrows):
            axes[1].plot(vs, [float(r["heatmap_f1_positives"]) for r in vrows], "o-",
                         label="heatmap F1, positives alone")
        if all(r["compat_ap"] for r in vrows):
            axes[1].plot(vs, [float(r["compat_ap"]) for r in vrows], "o-", label="compatibility AP")
        axes[1].set_ylim(0, 1)
        axes[1].legend()
    axes[1].set_xlabel("step")
    axes[1].set_title("validation (unseen CAD models)")
    path = run / "curves.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
