"""TorchScript modules and whole pickled `nn.Module`s.

TorchScript runs in torch's own interpreter and is loaded freely. A pickled module runs arbitrary Python when
unpickled, so it is loaded only with `trust=True` (the CLI's --trust-checkpoint).
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import torch

from pwconvert.errors import AgentError
from pwconvert.torch_onnx import export_module


def load_torchscript(path: Path) -> torch.nn.Module:
    try:
        module = torch.jit.load(str(path), map_location="cpu")
    except Exception as exc:  # noqa: BLE001 - torch raises RuntimeError with varied messages
        raise AgentError(f"{path}: looks like a TorchScript archive but torch.jit.load failed: {last_line(exc)}. Re-save it with torch.jit.save.") from None
    return module.eval()


def load_pickled_module(path: Path, trust: bool) -> torch.nn.Module:
    """Load a `torch.save(module)` file: weights-only first, full unpickling only when trusted."""
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        if not trust:
            raise AgentError(
                f"{path}: this is a pickled torch module, and loading it runs arbitrary Python code from the file. "
                "pwconvert refuses it by default. If you trust where it came from, rerun with --trust-checkpoint; "
                "better, save the agent as TorchScript (torch.jit.script(agent).save('agent.pt')), which loads safely."
            ) from None
        try:
            obj = torch.load(path, map_location="cpu", weights_only=False)  # trusted by the user's explicit flag
        except (ModuleNotFoundError, AttributeError) as exc:
            raise AgentError(
                f"{path}: the pickle refers to code that cannot be imported here ({exc}). Put the module that defines "
                "the agent's class on PYTHONPATH, or save the agent as TorchScript instead."
            ) from None
    except Exception as exc:  # noqa: BLE001 - corrupt archives raise RuntimeError and others
        raise AgentError(f"{path}: torch.load failed: {last_line(exc)}. Check that the file is complete and was written by torch.save.") from None
    if isinstance(obj, torch.nn.Module):
        return obj.eval()
    if isinstance(obj, dict) and obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        keys = ", ".join(list(obj)[:3])
        raise AgentError(
            f"{path}: holds a state dict ({len(obj)} tensors: {keys}, ...), not a module, so pwconvert cannot know "
            "the network it belongs to. Save the whole module instead, ideally as TorchScript "
            "(torch.jit.script(agent).save('agent.pt'))."
        )
    raise AgentError(f"{path}: torch.load gave a {type(obj).__name__}, not an nn.Module. Save the agent module itself.")


def last_line(exc: BaseException) -> str:
    """The informative line of an exception; TorchScript errors carry a long serialized traceback first."""
    lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()]
    return lines[-1] if lines else type(exc).__name__


def first_linear(module: torch.nn.Module) -> tuple[str, int] | None:
    """(name, in_features) of the first nn.Linear, if the module starts with one; TorchScript included."""
    for name, sub in module.named_modules():
        weight = getattr(sub, "weight", None)
        if isinstance(weight, torch.Tensor) and weight.ndim == 2 and getattr(sub, "original_name", type(sub).__name__) == "Linear":
            return name, int(weight.shape[1])
        if isinstance(weight, torch.Tensor) and weight.ndim > 2:  # a convolution comes first
            return None
    return None


def _input_hint(module: torch.nn.Module) -> str:
    first = first_linear(module)
    return f" Its first linear layer '{first[0]}' takes {first[1]} features." if first else ""


def module_reference(module: torch.nn.Module, path: Path):
    """The module's forward as numpy -> numpy, with errors that say what the agent returned."""

    def forward(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            try:
                out = module(torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32)))
            except Exception as exc:  # noqa: BLE001 - user code
                raise AgentError(
                    f"{path}: the agent fails on a batch of observations of shape {tuple(obs.shape)} from the "
                    f"environment: {last_line(exc)}.{_input_hint(module)} Check that env.id is the "
                    "environment the agent was trained on."
                ) from None
        if not isinstance(out, torch.Tensor):
            raise AgentError(
                f"{path}: the agent returns a {type(out).__name__}; pwconvert needs forward(obs) to return one "
                "tensor, the final linear layer's output (for an actor-critic, wrap just the actor)."
            )
        return out.detach().numpy()

    return forward


def module_to_onnx(module: torch.nn.Module, obs_shape: tuple[int, ...], path: Path):
    """The whole agent as an ONNX graph (obs -> output), ready to be split."""
    example = torch.zeros((2, *obs_shape), dtype=torch.float32)
    try:
        return export_module(module, example, "obs", ["output"])
    except RuntimeError as exc:
        raise AgentError(
            f"{path}: the agent could not be exported to ONNX: {last_line(exc)}. pwconvert needs a forward pass "
            "that torch.export or the TorchScript exporter can follow (no data-dependent Python control flow)."
        ) from None
