"""Torch checkpoints: TorchScript modules, whole pickled `nn.Module`s, and state dicts built by a factory.

TorchScript runs in torch's own interpreter and is loaded freely. A pickled module runs arbitrary Python when
unpickled, so it is loaded only with `trust=True` (the CLI's --trust-checkpoint). A state dict is loaded with
`weights_only=True` into the module that the manifest's `agent.factory` (the user's own code) builds.
"""

from __future__ import annotations

import importlib
import io
import pickle
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pwconvert.agents.blackbox import BlackBox, split_agent
from pwconvert.agents.formats import LoadRequest
from pwconvert.agents.torch_onnx import export_module
from pwconvert.errors import AgentError
from pwconvert.manifest import AgentSpec
from pwconvert.runtime.integrity import sha256_file

_STATE_DICT_KEYS = ("state_dict", "model_state_dict", "model", "policy")


def last_line(exc: BaseException) -> str:
    """The informative line of an exception; TorchScript errors carry a long serialized traceback first."""
    lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()]
    return lines[-1] if lines else type(exc).__name__


def load_torchscript(path: Path) -> torch.nn.Module:
    try:
        module = torch.jit.load(str(path), map_location="cpu")
    except Exception as exc:  # noqa: BLE001 - torch raises RuntimeError with varied messages
        raise AgentError(f"{path}: looks like a TorchScript archive but torch.jit.load failed: {last_line(exc)}. Re-save it with torch.jit.save.") from exc
    return module.eval()


def load_weights(source: Path | bytes, where: str) -> Any:
    """`torch.load(..., weights_only=True)`: tensors and plain containers only, never code."""
    try:
        with warnings.catch_warnings():  # SB3 writes protocol 4, which torch's weights-only loader reads but flags
            warnings.filterwarnings("ignore", message="Detected pickle protocol")
            return torch.load(io.BytesIO(source) if isinstance(source, bytes) else source, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise
    except Exception as exc:  # noqa: BLE001 - corrupt archives raise RuntimeError and others
        raise AgentError(f"{where}: torch.load failed: {last_line(exc)}. Check that the file is complete and was written by torch.save.") from exc


def load_torch_module(path: Path, spec: AgentSpec, trust: bool) -> torch.nn.Module:
    """A `torch.save` file: a state dict (with agent.factory), or a whole module (only with `trust`)."""
    try:
        obj = load_weights(path, str(path))
    except pickle.UnpicklingError as exc:
        if not trust:
            raise AgentError(
                f"{path}: this is a pickled torch module, and loading it runs arbitrary Python code from the file. "
                "pwconvert refuses it by default. If you trust where it came from, rerun with --trust-checkpoint; "
                "better, save the agent as TorchScript (torch.jit.script(agent).save('agent.pt')), which loads safely, "
                "or save its state_dict and name a factory in agent.factory."
            ) from exc
        try:
            obj = torch.load(path, map_location="cpu", weights_only=False)  # trusted by the user's explicit flag
        except (ModuleNotFoundError, AttributeError) as exc:
            raise AgentError(
                f"{path}: the pickle refers to code that cannot be imported here ({exc}). Put the module that defines "
                "the agent's class on PYTHONPATH, or save the agent as TorchScript instead."
            ) from exc
        except Exception as exc:  # noqa: BLE001 - a damaged pickle raises UnpicklingError, EOFError, ValueError, ...
            raise AgentError(f"{path}: torch.load failed: {last_line(exc)}. Check that the file is complete and was written by torch.save.") from exc
    if isinstance(obj, torch.nn.Module):
        return obj.eval()
    state = _state_dict_of(obj)
    if state is None:
        raise AgentError(f"{path}: torch.load gave a {type(obj).__name__}, neither an nn.Module nor a state dict. Save the agent module or its state_dict.")
    if spec.factory is None:
        raise AgentError(
            f"{path}: holds a state dict ({len(state)} tensors: {', '.join(list(state)[:3])}, ...), not a module, so "
            "pwconvert cannot know the network it belongs to. Name the function that builds the module in the "
            "manifest as agent.factory: 'package.module:function', or save the whole module as TorchScript."
        )
    module = build_with_factory(spec)
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        reasons = " ".join(line.strip() for line in str(exc).splitlines()[1:4] if line.strip())
        raise AgentError(
            f"{path}: the state dict does not fit the module that agent.factory '{spec.factory}' builds: {reasons}. "
            "Make the factory build the same architecture the weights were saved from."
        ) from exc
    return module.eval()


def _state_dict_of(obj: Any) -> dict[str, torch.Tensor] | None:
    """The tensors of a state dict, also when nested under a common key such as 'state_dict'."""
    if isinstance(obj, dict) and obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        return obj
    if isinstance(obj, dict):
        for key in _STATE_DICT_KEYS:
            if key in obj:
                return _state_dict_of(obj[key])
    return None


def build_with_factory(spec: AgentSpec) -> torch.nn.Module:
    """Call `package.module:function` (searched first beside the manifest) to build the agent's module."""
    module_name, _, attribute = (spec.factory or "").partition(":")
    where = f"agent.factory '{spec.factory}'"
    added = spec.base_dir is not None and str(spec.base_dir) not in sys.path
    if added:
        sys.path.insert(0, str(spec.base_dir))
    try:
        factory: Callable[[], Any] = getattr(importlib.import_module(module_name), attribute)
    except ModuleNotFoundError as exc:
        raise AgentError(f"{where}: module '{exc.name}' not found beside the manifest or on PYTHONPATH. Fix the name or add its folder to PYTHONPATH.") from exc
    except AttributeError as exc:
        raise AgentError(f"{where}: module '{module_name}' has no '{attribute}'. Name a function that returns the agent's nn.Module.") from exc
    finally:
        if added:
            sys.path.remove(str(spec.base_dir))
    try:
        module = factory()
    except Exception as exc:  # noqa: BLE001 - user code
        raise AgentError(f"{where} failed when called without arguments: {last_line(exc)}.") from exc
    if not isinstance(module, torch.nn.Module):
        raise AgentError(f"{where} returned a {type(module).__name__}, not an nn.Module.")
    return module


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


def module_reference(module: torch.nn.Module, path: Path) -> Callable[[np.ndarray], np.ndarray]:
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
                ) from exc
        if not isinstance(out, torch.Tensor):
            raise AgentError(
                f"{path}: the agent returns a {type(out).__name__}; pwconvert needs forward(obs) to return one "
                "tensor, the final linear layer's output (for an actor-critic, wrap just the actor)."
            )
        return out.detach().numpy()

    return forward


def black_box_from_module(
    module: torch.nn.Module, obs_shape: tuple[int, ...], fmt: str, path: Path, head: str | None, latent: str | None = None, **extra: Any
) -> BlackBox:
    """Export the whole agent to ONNX and split it at `latent` or its final linear layer (`extra` fills BlackBox fields)."""
    reference = module_reference(module, path)
    reference(np.zeros((2, *obs_shape), np.float32))  # a shape mismatch is reported here, plainly
    try:
        model = export_module(module, torch.zeros((2, *obs_shape), dtype=torch.float32), "obs", ["output"])
    except RuntimeError as exc:
        raise AgentError(
            f"{path}: the agent could not be exported to ONNX: {last_line(exc)}. pwconvert needs a forward pass "
            "that torch.export or the TorchScript exporter can follow (no data-dependent Python control flow)."
        ) from exc
    return BlackBox(fmt, path, sha256_file(path), split_agent(model, head, latent, path), reference, **extra)


def load_torch_black_box(request: LoadRequest) -> BlackBox:
    """TorchScript or torch.save'd agent -> BlackBox; without `observation` the input is the first layer's width."""
    path, fmt, spec, observation, trust = request.path, request.format, request.spec, request.observation, request.trust
    module = load_torchscript(path) if fmt == "torchscript" else load_torch_module(path, spec, trust)
    if observation is None:
        first = first_linear(module)
        if first is None:
            raise AgentError(f"{path}: the agent does not start with a linear layer, so its input shape is unknown. Give the environment (--env ENV_ID).")
        shape: tuple[int, ...] = (first[1],)
    else:
        shape = observation.shape
    details = {"factory": spec.factory} if spec.factory and fmt == "torch" else {}
    return black_box_from_module(module, shape, fmt, path, spec.head, spec.latent, details=details)
