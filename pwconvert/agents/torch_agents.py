"""Torch checkpoints: TorchScript modules, whole pickled `nn.Module`s, and state dicts built by a factory.

TorchScript runs in torch's own interpreter and is loaded freely. A pickled module runs arbitrary Python when
unpickled, so it is loaded only with `trust=True` (the CLI's --trust-checkpoint). A state dict is loaded with
`weights_only=True` into the module that the manifest's `agent.factory` (the user's own code) builds.
"""

from __future__ import annotations

import io
import json
import pickle
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pwconvert.agents.batchnorm import batchnorm_layers, per_state_module, per_state_problem, train_mode_twin
from pwconvert.agents.blackbox import BlackBox, split_agent
from pwconvert.agents.factory import build_with_factory, last_line, on_sys_path
from pwconvert.agents.formats import LoadRequest
from pwconvert.agents.torch_onnx import export_module
from pwconvert.errors import AgentError
from pwconvert.manifest import AgentSpec
from pwconvert.runtime.integrity import sha256_file

_STATE_DICT_KEYS = ("state_dict", "model_state_dict", "model", "policy")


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


def _pickled_class_module(path: Path) -> str:
    """The module of the class a plain pickle holds, read without running it ('' when unreadable or not an object)."""
    from pwconvert.agents.safe_pickle import Inert, inert_load

    try:
        obj = inert_load(path)
    except Exception:  # noqa: BLE001 - not a plain pickle (a legacy torch.save archive, a damaged file)
        return ""
    return str(getattr(obj, "pickled_module", "")) if isinstance(obj, Inert) else ""


def load_torch_module(path: Path, spec: AgentSpec, trust: bool, factory_record: dict[str, Any] | None = None) -> torch.nn.Module:
    """A `torch.save` file: a state dict (with agent.factory), or a whole module (only with `trust`).

    `factory_record`, when given, receives what identifies the factory (name, kwargs, source file, its sha256).
    """
    try:
        obj = load_weights(path, str(path))
    except pickle.UnpicklingError as exc:
        if _pickled_class_module(path).startswith("stable_baselines3.common.vec_env"):
            raise AgentError(
                f"{path}: this is stable-baselines3 VecNormalize statistics (VecNormalize.save), not an agent. Give the "
                "agent's zip (model.save) as AGENT and this file as --vecnormalize FILE."
            ) from exc
        if not trust:
            raise AgentError(
                f"{path}: this is a pickled torch module, and loading it runs arbitrary Python code from the file. "
                "pwconvert refuses it by default. If you trust where it came from, rerun with --trust-checkpoint; "
                "better, save the agent as TorchScript (torch.jit.script(agent).save('agent.pt')), which loads safely, "
                "or save its state_dict and name a factory in agent.factory."
            ) from exc
        searched = list(dict.fromkeys(str(d.resolve()) for d in (spec.base_dir, path.parent) if d is not None))
        try:
            with on_sys_path(searched):  # the class's module, as a factory's, may sit beside the manifest or the checkpoint
                obj = torch.load(path, map_location="cpu", weights_only=False)  # trusted by the user's explicit flag
        except (ModuleNotFoundError, AttributeError) as exc:
            raise AgentError(
                f"{path}: the pickle refers to code that cannot be imported here ({exc}; looked in {', '.join(searched)} and on "
                "PYTHONPATH). Put the module that defines the agent's class there, or save the agent as TorchScript instead."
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
    module = build_with_factory(spec, factory_record)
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


def _select(out: Any, output: int | None, path: Path) -> torch.Tensor:
    """The action output of a forward's result: the tensor itself, or element `output` of a tuple or list."""
    if isinstance(out, torch.Tensor):
        if output not in (None, 0):
            raise AgentError(f"{path}: agent.output is {output}, but the agent's forward returns one tensor. Remove agent.output.")
        return out
    if isinstance(out, (tuple, list)):
        shapes = ", ".join(f"{k}: {tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__}" for k, x in enumerate(out))
        if output is None:
            raise AgentError(
                f"{path}: the agent returns a {type(out).__name__} of {len(out)} elements ({shapes}); pwconvert needs to know "
                "which one the action comes from. Set agent.output: N to that element's index (and, if another element is "
                "the latent, agent.latent: {output: M})."
            )
        if not 0 <= output < len(out):
            raise AgentError(f"{path}: agent.output is {output}, but the agent's forward returns {len(out)} elements ({shapes}). Set agent.output to one of 0..{len(out) - 1}.")
        if not isinstance(out[output], torch.Tensor):
            raise AgentError(f"{path}: agent.output {output} is a {type(out[output]).__name__}, not a tensor ({shapes}).")
        return out[output]
    raise AgentError(
        f"{path}: the agent returns a {type(out).__name__}; pwconvert needs forward(obs) to return one "
        "tensor, the final linear layer's output (for an actor-critic, wrap just the actor), or a tuple with agent.output."
    )


def module_reference(module: torch.nn.Module, path: Path, output: int | None = None, one_by_one: bool = False) -> Callable[[np.ndarray], np.ndarray]:
    """The module's forward as numpy -> numpy (its action output), with errors that say what the agent returned.

    `one_by_one`: each state goes through the module alone (batch size 1), as an agent left in train mode sees it.
    """

    def run(obs: np.ndarray) -> Any:
        with torch.no_grad():
            try:
                batch = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))
                if not one_by_one:
                    return _select(module(batch), output, path).detach().numpy()
                rows = [_select(module(batch[k : k + 1]), output, path).detach().numpy() for k in range(len(batch))]
                return np.concatenate(rows) if rows else np.zeros((0,), np.float32)
            except AgentError:
                raise
            except Exception as exc:  # noqa: BLE001 - user code
                raise AgentError(
                    f"{path}: the agent fails on a batch of observations of shape {tuple(obs.shape)} from the "
                    f"environment: {last_line(exc)}.{_input_hint(module)} Check that env.id is the "
                    "environment the agent was trained on."
                ) from exc

    return run


def black_box_from_module(
    module: torch.nn.Module, obs_shape: tuple[int, ...], fmt: str, path: Path, head: str | None, latent: str | dict[str, int] | None = None,
    output: int | None = None, batchnorm: str = "running", **extra: Any
) -> BlackBox:
    """Export the whole agent to ONNX and split it at `latent` or its final linear layer (`extra` fills BlackBox fields).

    `output` picks the action element of a tuple output; `latent` may be `{output: N}` (z is element N).
    `batchnorm: per_state` exports the agent with each BatchNorm layer normalising each state on its own; the
    reference it is checked against is the agent with its BatchNorm layers in train mode, one state at a time.
    """
    norms = batchnorm_layers(module)
    reference = module_reference(module, path, output)
    reference(np.zeros((2, *obs_shape), np.float32))  # a shape mismatch is reported here, plainly
    details = dict(extra.pop("details", None) or {})
    other = None
    exported = module
    if norms:
        details["batchnorm layers"] = ", ".join(f"{name} ({kind})" for name, kind in norms)
        details["batchnorm"] = batchnorm
        problem = per_state_problem(module, obs_shape)
        if batchnorm == "per_state":
            if problem is not None:
                raise AgentError(f"{path}: agent.batchnorm is per_state, but {problem}.")
            if isinstance(module, torch.jit.ScriptModule):
                raise AgentError(
                    f"{path}: agent.batchnorm: per_state needs the agent as a Python torch module (a state dict with "
                    "agent.factory, or a pickled module): a TorchScript module's BatchNorm layers cannot be replaced for "
                    "export. Save its state_dict and name the class's factory, or use agent.batchnorm: running."
                )
            other = reference
            reference = module_reference(train_mode_twin(module), path, output, one_by_one=True)
            exported = per_state_module(module)
        elif problem is None:
            other = module_reference(train_mode_twin(module), path, output, one_by_one=True)
    elif batchnorm == "per_state":
        raise AgentError(f"{path}: agent.batchnorm is per_state, but the agent has no BatchNorm layer. Remove agent.batchnorm.")
    example = torch.zeros((2, *obs_shape), dtype=torch.float32)
    with torch.no_grad():
        count = _output_count(exported(example))
    names = ["output"] if count == 1 else [f"output_{k}" for k in range(count)]
    try:
        model = export_module(exported, example, "obs", names)
    except RuntimeError as exc:
        raise AgentError(
            f"{path}: the agent could not be exported to ONNX: {last_line(exc)}. pwconvert needs a forward pass "
            "that torch.export or the TorchScript exporter can follow (no data-dependent Python control flow)."
        ) from exc
    if len(model.graph.output) != count:
        raise AgentError(
            f"{path}: the agent's forward returns {count} elements but its ONNX graph has {len(model.graph.output)} outputs "
            "(nested tuples or dicts are flattened). Make forward return a flat tuple of tensors."
        )
    split = split_agent(model, head, latent, path, output)
    return BlackBox(fmt, path, sha256_file(path), split, reference, details=details, other_batchnorm=other, **extra)


def _output_count(out: Any) -> int:
    return len(out) if isinstance(out, (tuple, list)) else 1


def load_torch_black_box(request: LoadRequest) -> BlackBox:
    """TorchScript or torch.save'd agent -> BlackBox; without `observation` the input is the first layer's width."""
    path, fmt, spec, observation, trust = request.path, request.format, request.spec, request.observation, request.trust
    record: dict[str, Any] = {}
    module = load_torchscript(path) if fmt == "torchscript" else load_torch_module(path, spec, trust, record)
    if observation is None:
        first = first_linear(module)
        if first is None:
            raise AgentError(f"{path}: the agent does not start with a linear layer, so its input shape is unknown. Give the environment (--env ENV_ID).")
        shape: tuple[int, ...] = (first[1],)
    else:
        shape = observation.shape
    details = {"factory": spec.factory} if spec.factory and fmt == "torch" else {}
    if record.get("kwargs"):
        details["factory_kwargs"] = json.dumps(record["kwargs"], sort_keys=True, default=str)
    return black_box_from_module(
        module, shape, fmt, path, spec.head, spec.latent, spec.output, spec.batchnorm or "running", details=details, factory=record or None,
    )
