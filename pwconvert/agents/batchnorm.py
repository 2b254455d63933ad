"""BatchNorm modes (`agent.batchnorm`): `running` (eval mode, running statistics) or `per_state`, what a module left
in train mode computes at batch size 1, made exportable by swapping each BatchNorm layer for PerStateNorm."""

from __future__ import annotations

import copy

import torch

from pwconvert.agents.factory import last_line

BATCHNORM_KINDS = ("BatchNorm1d", "BatchNorm2d", "BatchNorm3d")


def batchnorm_layers(module: torch.nn.Module) -> list[tuple[str, str]]:
    """(module path, kind) of every BatchNorm layer, TorchScript included."""
    found = []
    for name, sub in module.named_modules():
        kind = getattr(sub, "original_name", None) if isinstance(sub, torch.jit.ScriptModule) else type(sub).__name__
        if kind in BATCHNORM_KINDS or isinstance(sub, torch.nn.modules.batchnorm._BatchNorm):
            found.append((name, kind if kind in BATCHNORM_KINDS else type(sub).__name__))
    return found


class PerStateNorm(torch.nn.Module):
    """A BatchNorm layer that normalises each state with its own statistics (mean and biased variance over every axis
    after the channel), then applies the layer's affine: what the layer computes in train mode at batch size 1."""

    def __init__(self, norm: torch.nn.Module) -> None:
        super().__init__()
        self.eps = float(norm.eps)
        affine = getattr(norm, "weight", None) is not None
        self.weight = torch.nn.Parameter(norm.weight.detach().clone(), requires_grad=False) if affine else None
        self.bias = torch.nn.Parameter(norm.bias.detach().clone(), requires_grad=False) if affine else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        axes = list(range(2, x.dim()))
        mean = x.mean(dim=axes, keepdim=True)
        centred = x - mean
        y = centred / torch.sqrt((centred * centred).mean(dim=axes, keepdim=True) + self.eps)
        if self.weight is not None:
            shape = [1, -1] + [1] * len(axes)
            y = y * self.weight.reshape(shape) + self.bias.reshape(shape)
        return y


def train_mode_twin(module: torch.nn.Module) -> torch.nn.Module:
    """A copy of the module in eval mode except its BatchNorm layers, which are in train mode (their running
    statistics, updated on the copy only, do not affect what train mode computes)."""
    twin = copy.deepcopy(module).eval()
    names = {name for name, _ in batchnorm_layers(twin)}
    for name, sub in twin.named_modules():
        if name in names:
            sub.train()
    return twin


def per_state_problem(module: torch.nn.Module, obs_shape: tuple[int, ...]) -> str | None:
    """Why the module's BatchNorm layers cannot normalise per state (a BatchNorm1d on (batch, features) input has one
    value per channel and state), or None when they can."""
    seen: dict[str, int] = {}
    hooks = []
    if not isinstance(module, torch.jit.ScriptModule):
        for name, sub in module.named_modules():
            if name in {n for n, _ in batchnorm_layers(module)}:
                hooks.append(sub.register_forward_pre_hook(lambda _m, args, name=name: seen.__setitem__(name, args[0].dim())))
    try:
        with torch.no_grad():
            module(torch.zeros((2, *obs_shape), dtype=torch.float32))
    except Exception:  # noqa: BLE001 - reported by the reference check with the agent's own error
        return None
    finally:
        for hook in hooks:
            hook.remove()
    flat = [name for name, dims in seen.items() if dims < 3]
    if flat:
        return (
            f"the BatchNorm layer{'s' if len(flat) > 1 else ''} {', '.join(repr(n) for n in flat)} normalise{'' if len(flat) > 1 else 's'} "
            "(batch, features) inputs: at batch size 1 each feature has one value, so there are no per-state statistics "
            "(torch refuses train mode there too). Use agent.batchnorm: running"
        )
    if isinstance(module, torch.jit.ScriptModule):
        try:
            with torch.no_grad():
                train_mode_twin(module)(torch.zeros((1, *obs_shape), dtype=torch.float32))
        except Exception as exc:  # noqa: BLE001 - e.g. "Expected more than 1 value per channel when training"
            return f"in train mode at batch size 1 the agent fails ({last_line(exc)}). Use agent.batchnorm: running"
    return None


def per_state_module(module: torch.nn.Module) -> torch.nn.Module:
    """A copy of the module, in eval mode, with each BatchNorm layer replaced by its PerStateNorm (exportable to ONNX)."""
    swapped = copy.deepcopy(module).eval()
    for name, _ in batchnorm_layers(swapped):
        parent_name, _, child = name.rpartition(".")
        parent = swapped.get_submodule(parent_name) if parent_name else swapped
        setattr(parent, child, PerStateNorm(getattr(parent, child)))
    return swapped.eval()
