"""Saving and loading network weights without pickle (``torch.load(weights_only=True)``).

A weights file holds ``{"format": "scan2cad.weights", "version": 1, "config": {...},
"state_dict": {...}, "info": {...}}``. Loading checks the format, that the configuration is
one this code can build, and that every tensor has the shape that configuration expects.
"""
from __future__ import annotations

from pathlib import Path

import torch

from .network import CONFIGS, CorrespondenceNet, NetworkConfig

FORMAT, VERSION = "scan2cad.weights", 1
SHIPPED = Path(__file__).resolve().parent / "weights" / "scan2cad_small.pt"


class WeightsError(ValueError):
    pass


def save_weights(path: str | Path, net: CorrespondenceNet, info: dict | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    state = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    torch.save({"format": FORMAT, "version": VERSION, "config": net.config.as_dict(), "state_dict": state,
                "info": info or {}}, tmp)
    tmp.replace(path)
    return path


def _config_from(data: dict, path: Path) -> NetworkConfig:
    try:
        cfg = NetworkConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})
    except TypeError as e:
        raise WeightsError(f"{path}: the network configuration is not one this version knows ({e})") from None
    return cfg


def checked_device(name: str | torch.device) -> torch.device:
    """The torch device ``name``, refused with the reason where this torch cannot run the network
    on it. Said before any file is read: torch would otherwise fail inside the weights file's
    loading, and the error would look like a broken file."""
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ValueError(f"device {name!r}: not a torch device name (cpu, cuda, cuda:1, ...)") from None
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"device {name}: the network runs on cpu or cuda")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {name}: this torch ({torch.__version__}) sees no CUDA GPU; use cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"device {name}: this machine has {torch.cuda.device_count()} CUDA GPU(s)")
    return device


def load_weights(path: str | Path | None = None, device: str | torch.device = "cpu") -> tuple[CorrespondenceNet, dict]:
    """(network in eval mode on ``device``, info) from a weights file; the shipped weights by default."""
    device = checked_device(device)
    path = Path(path) if path else SHIPPED
    if not path.is_file():
        hint = " (the shipped weights are made by 'make weights')" if path == SHIPPED else ""
        raise FileNotFoundError(f"{path}: no such weights file{hint}")
    try:
        # Read onto the CPU and moved after: a file saved from a GPU's tensors loads on any machine.
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise WeightsError(f"{path}: not a readable weights file ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise WeightsError(f"{path}: not a scan2cad weights file (format {data.get('format') if isinstance(data, dict) else None!r})")
    if data.get("version") != VERSION:
        raise WeightsError(f"{path}: weights format version {data.get('version')!r}, this code reads {VERSION}")
    net = CorrespondenceNet(_config_from(data.get("config", {}), path))
    expected = net.state_dict()
    state = data.get("state_dict", {})
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = [k for k in expected if k in state and tuple(state[k].shape) != tuple(expected[k].shape)]
    if missing or unexpected or wrong:
        raise WeightsError(f"{path}: weights do not fit the '{net.config.name}' network: "
                           f"{len(missing)} missing, {len(unexpected)} unexpected, {len(wrong)} of the wrong shape"
                           + (f" (e.g. {(missing + unexpected + wrong)[0]})" if missing or unexpected or wrong else ""))
    net.load_state_dict(state)
    net.to(device).eval()
    return net, data.get("info", {})


def known_configs() -> list[str]:
    return sorted(CONFIGS)
