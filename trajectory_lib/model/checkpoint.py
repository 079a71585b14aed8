"""Checkpoints and exported weights in safetensors: nothing is ever unpickled (SPEC 6).

Checkpoint (``checkpoint.safetensors``, rewritten after every epoch, written to a temporary
name and renamed, so a kill leaves the previous one whole). Tensors::

    model.<name>                  model state_dict
    best.<name>                   the best weights so far (early stopping restores them)
    ema.<name>                    the weights' moving average, when the loop keeps one (ema_decay)
    optim.state.<param>.<key>     optimiser state tensors (RMSprop: step, square_avg)
    rng.torch, rng.cuda.<i>       torch RNG states (uint8)

and, in the safetensors header metadata, ``state``: JSON with the epoch, early-stopping state,
history, optimiser param_groups and non-tensor state, numpy and Python RNG states, and the
configuration fingerprint a resume must match.

Exported weights: ``model.safetensors`` (state_dict only) with a ``model.json`` sidecar
(format, model config, task list, dataset version, epoch, validation loss, weights sha256).
"""

from __future__ import annotations

import json
import os
import random
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save

from trajectory_lib.core.fileio import sha256_file, write_bytes_atomic, write_json_atomic
from trajectory_lib.model.formats import CHECKPOINT, PCA_FORMAT, SIDECAR, WEIGHTS, WEIGHTS_FORMAT

__all__ = ["CHECKPOINT", "PCA_FORMAT", "SIDECAR", "WEIGHTS", "WEIGHTS_FORMAT", "NotSafetensors", "load_checkpoint",
           "load_weights", "read_checkpoint_state", "read_sidecar", "require_safetensors", "save_checkpoint",
           "save_weights"]


def _cpu(t: torch.Tensor) -> torch.Tensor:
    return t.detach().to("cpu").contiguous()


def rng_states() -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """torch (CPU, CUDA) RNG states as uint8 tensors; numpy's and Python's as JSON."""
    tensors = {"rng.torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng.cuda.{i}"] = s
    kind, key, pos, has_gauss, gauss = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    return tensors, {"numpy": [kind, key.tolist(), pos, has_gauss, gauss],
                     "python": [version, list(internal), gauss_next]}


def set_rng_states(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    torch.set_rng_state(tensors["rng.torch"])
    cuda = [tensors[k] for k in sorted(k for k in tensors if k.startswith("rng.cuda."))]
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(cuda)
    kind, key, pos, has_gauss, gauss = meta["numpy"]
    np.random.set_state((kind, np.array(key, np.uint32), pos, has_gauss, gauss))
    version, internal, gauss_next = meta["python"]
    random.setstate((version, tuple(internal), gauss_next))


def save_checkpoint(path: str | os.PathLike[str], model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                    state: dict[str, Any], best: dict[str, torch.Tensor] | None = None,
                    averaged: torch.nn.Module | None = None) -> Path:
    """Model, best weights, optimiser and RNG states plus the JSON ``state``, atomically;
    ``averaged``: the moving average of the weights (training.py), when there is one."""
    tensors = {f"model.{k}": _cpu(v) for k, v in model.state_dict().items()}
    if averaged is not None:
        tensors.update({f"ema.{k}": _cpu(v) for k, v in averaged.state_dict().items()})
    for k, v in (best or {}).items():
        tensors[f"best.{k}"] = _cpu(v)
    opt = optimizer.state_dict()
    opt_other: dict[str, dict[str, Any]] = {}
    for pid, st in opt["state"].items():
        for key, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"optim.state.{pid}.{key}"] = _cpu(v)
            else:
                opt_other.setdefault(str(pid), {})[key] = v
    rng_t, rng_j = rng_states()
    tensors.update(rng_t)
    meta = {"state": state, "optim": {"param_groups": opt["param_groups"], "other": opt_other}, "rng": rng_j}
    path = Path(path)
    write_bytes_atomic(path, save(tensors, metadata={"state": json.dumps(meta)}))
    return path


class NotSafetensors(ValueError):
    """A weights or checkpoint file that is not safetensors (a pickle, a zip, damage): refused."""


def require_safetensors(path: str | os.PathLike[str]) -> Path:
    """``path`` if it is a safetensors file (an 8-byte little-endian header length, then that
    many bytes of a JSON header inside the file); else NotSafetensors. Checked before any
    reader sees the file: a pickle planted under a weights name is never unpickled."""
    path = Path(path)
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(9)
    n = int.from_bytes(head[:8], "little") if len(head) == 9 else -1
    if not (2 <= n <= size - 8 and head[8:9] == b"{"):
        kind = ("a pickle" if head[:1] == b"\x80" else "a zip archive (torch.save)" if head[:2] == b"PK"
                else "not safetensors")
        raise NotSafetensors(f"{path}: {kind}, refused (weights and checkpoints are read only as safetensors, "
                             "never unpickled); delete the file or restore it")
    return path


def read_checkpoint_state(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The JSON ``state`` of a checkpoint, without reading its tensors."""
    with safe_open(str(require_safetensors(path)), "pt") as f:
        return json.loads(f.metadata()["state"])["state"]


def load_checkpoint(path: str | os.PathLike[str], model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                    restore_rng: bool = True, averaged: torch.nn.Module | None = None
                    ) -> tuple[dict[str, Any], dict[str, torch.Tensor] | None]:
    """Restore model, optimiser (and RNG), and ``averaged`` when given, in place; returns (JSON
    state, best weights or None)."""
    path = require_safetensors(path)
    with safe_open(str(path), "pt") as f:
        meta = json.loads(f.metadata()["state"])
    tensors = load_file(str(path))
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    best = {k[5:]: v for k, v in tensors.items() if k.startswith("best.")} or None
    if averaged is not None:
        ema = {k[4:]: v for k, v in tensors.items() if k.startswith("ema.")}
        if not ema:
            raise ValueError(f"{path}: no moving average of the weights to resume (saved without ema_decay)")
        averaged.load_state_dict(ema)
    opt_state: dict[int, dict[str, Any]] = {}
    for k, v in tensors.items():
        if k.startswith("optim.state."):
            pid, key = k[len("optim.state."):].split(".", 1)
            opt_state.setdefault(int(pid), {})[key] = v
    for pid, other in meta["optim"]["other"].items():
        opt_state.setdefault(int(pid), {}).update(other)
    optimizer.load_state_dict({"state": dict(sorted(opt_state.items())), "param_groups": meta["optim"]["param_groups"]})
    _match_param_layouts(optimizer)
    if restore_rng:
        set_rng_states({k: v for k, v in tensors.items() if k.startswith("rng.")}, meta["rng"])
    return meta["state"], best


def _match_param_layouts(optimizer: torch.optim.Optimizer) -> None:
    """Give each restored moment its parameter's memory layout. The file holds them contiguous,
    the convolutions' weights are channels-last (cvae.py), and AdamW's fused kernel pairs elements
    by memory position: with mismatched strides it would mix the moments of different weights."""
    for group in optimizer.param_groups:
        for p in group["params"]:
            for key, v in optimizer.state.get(p, {}).items():
                if isinstance(v, torch.Tensor) and v.shape == p.shape and v.stride() != p.stride():
                    optimizer.state[p][key] = torch.empty_like(p, dtype=v.dtype).copy_(v)


def save_weights(out_dir: str | os.PathLike[str], state_dict: dict[str, torch.Tensor],
                 metadata: dict[str, Any]) -> tuple[Path, Path]:
    """``model.safetensors`` + ``model.json`` sidecar in ``out_dir`` (both atomic)."""
    out = Path(out_dir)
    weights = out / WEIGHTS
    write_bytes_atomic(weights, save({k: _cpu(v) for k, v in state_dict.items()}))
    side = {"format": WEIGHTS_FORMAT, **metadata, "weights_sha256": sha256_file(weights)}
    return weights, write_json_atomic(side, out / SIDECAR)


def read_sidecar(weights_path: str | os.PathLike[str]) -> dict[str, Any]:
    side = Path(weights_path).with_name(SIDECAR)
    meta = json.loads(side.read_text())
    if meta.get("format") not in (WEIGHTS_FORMAT, PCA_FORMAT):
        raise ValueError(f"{side}: format {meta.get('format')!r}, expected {WEIGHTS_FORMAT!r} or {PCA_FORMAT!r}")
    return meta


def load_weights(weights_path: str | os.PathLike[str], device: str | torch.device = "cpu"
                 ) -> tuple[torch.nn.Module, dict[str, Any]]:
    """A CVAE (or the pca baseline, by the sidecar's format) from ``model.safetensors`` and its
    sidecar (safetensors only, no pickle); checks the weights' sha256 against the sidecar.
    Returns (model in eval mode, sidecar)."""
    from trajectory_lib.model.config import model_from_dict
    from trajectory_lib.model.cvae import CVAE

    meta = read_sidecar(weights_path)
    require_safetensors(weights_path)
    if sha256_file(weights_path) != meta["weights_sha256"]:
        raise ValueError(f"{weights_path}: sha256 differs from its sidecar (corrupt or replaced)")
    if meta["format"] == PCA_FORMAT:
        from trajectory_lib.model.pca import load

        return load(weights_path, meta, device), meta
    model = CVAE(model_from_dict(meta["model_config"]))
    model.load_state_dict(load_file(str(weights_path), device=str(device)))
    return model.to(device).eval(), meta


def config_dict(cfg: Any) -> dict[str, Any]:
    """A config dataclass as JSON-ready dict (tuples become lists)."""
    return json.loads(json.dumps(asdict(cfg)))
