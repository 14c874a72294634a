"""Training checkpoints: the parameters, Adam moments, strategy state and photometric model of one step.

``RUN/splat/checkpoints/step_%06d.pt`` is a flat dict of tensors (loadable with ``weights_only=True``),
written atomically; only the newest is kept (:func:`write_checkpoint`), and an interrupted
training continues from it (:func:`latest_checkpoint`, :func:`load_checkpoint`).
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

import torch

from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import remove_written, write_bytes_atomic
from arthrosplat.splat.config import TrainConfig
from arthrosplat.splat.initialisation import PARAM_NAMES, make_optimizers
from arthrosplat.splat.photometric import PhotometricModel


def save_checkpoint(
    path: Path,
    step: int,
    params: torch.nn.ParameterDict,
    optimizers: dict[str, torch.optim.Adam],
    strategy_state: dict[str, Any],
    photometric: PhotometricModel | None = None,
    photometric_optimizer: torch.optim.Adam | None = None,
) -> None:
    """Write a checkpoint atomically: a flat dict of tensors (loadable with ``weights_only=True``).

    The photometric model (state and Adam moments) goes into the same file, so a resumed run
    continues from one consistent step.
    """
    data: dict[str, torch.Tensor] = {"step": torch.tensor(step, dtype=torch.int64)}
    for name in PARAM_NAMES:
        param = params[name]
        data[f"param/{name}"] = param.detach().cpu().clone()
        data.update(_adam_moments(optimizers[name], param, f"adam/{name}"))
    if photometric is not None:
        for name, tensor in photometric.state_dict().items():
            data[f"photometric/state/{name}"] = tensor.detach().cpu().clone()
        if photometric_optimizer is not None:
            for name, param in photometric.named_parameters():
                data.update(_adam_moments(photometric_optimizer, param, f"photometric/adam/{name}"))
    for key in ("grad2d", "count"):
        if strategy_state.get(key) is not None:
            data[f"strategy/{key}"] = strategy_state[key].detach().cpu().clone()
    data["strategy/scene_scale"] = torch.tensor(strategy_state["scene_scale"], dtype=torch.float64)
    if strategy_state.get("robust_threshold") is not None:
        data["strategy/robust_threshold"] = torch.tensor(strategy_state["robust_threshold"], dtype=torch.float64)
    buffer = io.BytesIO()
    torch.save(data, buffer)
    write_bytes_atomic(path, buffer.getvalue())


def load_checkpoint(
    path: Path,
    conf: TrainConfig,
    device: torch.device,
    photometric: PhotometricModel | None = None,
    photometric_optimizer: torch.optim.Adam | None = None,
) -> tuple[int, torch.nn.ParameterDict, dict[str, torch.optim.Adam], dict[str, Any]]:
    """Restore ``(step, params, optimizers, strategy_state)`` from :func:`save_checkpoint`'s file.

    A ``photometric`` model and its optimizer, when given, are restored in place.
    """
    try:
        data = torch.load(path, map_location=device, weights_only=True)
        params = torch.nn.ParameterDict(
            {name: torch.nn.Parameter(data[f"param/{name}"].contiguous()) for name in PARAM_NAMES}
        )
        scene_scale = float(data["strategy/scene_scale"])
        step = int(data["step"])
    except (KeyError, RuntimeError, EOFError, OSError, ValueError, pickle.UnpicklingError) as exc:
        raise ArthrosplatError(
            f"checkpoint {path} is unreadable ({type(exc).__name__}: {exc}); rerun the splat stage with --force"
        ) from None
    optimizers = make_optimizers(params, conf, scene_scale)
    for name in PARAM_NAMES:
        _restore_adam_moments(optimizers[name], params[name], data, f"adam/{name}")
    if photometric is not None:
        prefix = "photometric/state/"
        saved = {key[len(prefix) :]: value for key, value in data.items() if key.startswith(prefix)}
        if not saved:
            raise ArthrosplatError(
                f"checkpoint {path} holds no photometric model but training asks for one; "
                f"rerun the splat stage with --force"
            )
        photometric.load_state_dict(saved)
        if photometric_optimizer is not None:
            for name, param in photometric.named_parameters():
                _restore_adam_moments(photometric_optimizer, param, data, f"photometric/adam/{name}")
    state = {"grad2d": data.get("strategy/grad2d"), "count": data.get("strategy/count"), "scene_scale": scene_scale}
    if "strategy/robust_threshold" in data:
        state["robust_threshold"] = float(data["strategy/robust_threshold"])
    return step, params, optimizers, state


def _adam_moments(optimizer: torch.optim.Adam, param: torch.Tensor, prefix: str) -> dict[str, torch.Tensor]:
    moments = optimizer.state.get(param, {})
    return {
        f"{prefix}/{key}": torch.as_tensor(moments[key]).detach().cpu().clone()
        for key in ("exp_avg", "exp_avg_sq", "step")
        if key in moments
    }


def _restore_adam_moments(
    optimizer: torch.optim.Adam, param: torch.Tensor, data: dict[str, torch.Tensor], prefix: str
) -> None:
    if f"{prefix}/exp_avg" in data:
        optimizer.state[param] = {
            "step": data[f"{prefix}/step"].cpu(),
            "exp_avg": data[f"{prefix}/exp_avg"],
            "exp_avg_sq": data[f"{prefix}/exp_avg_sq"],
        }


def latest_checkpoint(folder: Path | None) -> Path | None:
    """The newest ``step_%06d.pt`` in ``folder``, or ``None``."""
    found = sorted(folder.glob("step_*.pt")) if folder is not None and folder.is_dir() else []
    return found[-1] if found else None


def write_checkpoint(
    folder: Path, step: int, params, optimizers, state, photometric=None, photometric_optimizer=None
) -> None:
    path = folder / f"step_{step:06d}.pt"
    save_checkpoint(path, step, params, optimizers, state, photometric, photometric_optimizer)
    for older in folder.glob("step_*.pt"):
        if older != path:
            remove_written(older)
