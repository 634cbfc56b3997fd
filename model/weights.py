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


def load_weights(path: str | Path | None = None, device: str = "cpu") -> tuple[CorrespondenceNet, dict]:
    """(network in eval mode, info) from a weights file; the shipped weights by default."""
    path = Path(path) if path else SHIPPED
    if not path.is_file():
        hint = " (the shipped weights are made by 'make weights')" if path == SHIPPED else ""
        raise FileNotFoundError(f"{path}: no such weights file{hint}")
    try:
        data = torch.load(path, map_location=device, weights_only=True)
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
