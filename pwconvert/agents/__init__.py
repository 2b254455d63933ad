"""Load any supported checkpoint into a `BlackBox`: detect the format, load safely, split at the head."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from pwconvert.agents.blackbox import BlackBox, split_graph
from pwconvert.agents.onnx_graph import LinearLayer
from pwconvert.errors import AgentError
from pwconvert.manifest import AgentSpec
from pwconvert.runtime import sha256_file
from pwconvert.spaces import ObservationSpace

__all__ = ["BlackBox", "LinearLayer", "detect_format", "load_black_box"]

SUPPORTED = ("torchscript", "torch")
_PICKLE_PROTOCOL_MARK = b"\x80"


def detect_format(path: Path) -> str:
    """The checkpoint format, from the file's content (not its extension)."""
    if not path.is_file():
        raise AgentError(f"{path}: agent checkpoint not found. Pass the path of a TorchScript or torch.save'd agent.")
    if zipfile.is_zipfile(path):
        try:
            with zipfile.ZipFile(path) as archive:
                names = archive.namelist()
        except zipfile.BadZipFile as exc:
            raise AgentError(f"{path}: a damaged zip archive ({exc}). Re-save the checkpoint.") from None
        if "policy.pth" in names and "data" in names:
            return "sb3"
        if any("/code/" in n for n in names) and any(n.endswith("constants.pkl") for n in names):
            return "torchscript"
        if any(n.endswith("data.pkl") for n in names):
            return "torch"
        raise AgentError(
            f"{path}: a zip archive, but not one pwconvert knows (found {', '.join(names[:4])}, ...). Expected a "
            "TorchScript module (torch.jit.save) or a torch.save'd module."
        )
    head = path.read_bytes()[:64]
    if head.startswith(_PICKLE_PROTOCOL_MARK):
        return "torch"  # torch.save in the legacy (non-zip) format
    if _looks_like_onnx(path):
        return "onnx"
    raise AgentError(
        f"{path}: not a checkpoint pwconvert recognises (it starts with bytes {head[:8].hex(' ')}). Expected a "
        "TorchScript module (torch.jit.save) or a torch.save'd nn.Module."
    )


def _looks_like_onnx(path: Path) -> bool:
    import onnx

    try:
        return len(onnx.load(str(path), load_external_data=False).graph.node) > 0
    except Exception:  # noqa: BLE001 - protobuf raises DecodeError and others for non-ONNX bytes
        return False


def load_black_box(path: str | Path, spec: AgentSpec, observation: ObservationSpace | None, trust: bool = False) -> BlackBox:
    """Load `path` as the manifest says and split it into encoder and head (not yet checked on real states).

    Without an `observation` space the input is taken to be a vector as wide as the first linear layer.
    """
    from pwconvert.agents import torch_agents

    path = Path(path)
    found = detect_format(path)
    if spec.format != "auto" and spec.format != found:
        raise AgentError(f"{path}: agent.format is '{spec.format}' but the file's content is a {found} checkpoint. Set agent.format to '{found}' or 'auto'.")
    if found not in SUPPORTED:
        raise AgentError(f"{path}: {found} checkpoints are not supported by this version of pwconvert; supported: {', '.join(SUPPORTED)}.")
    module = torch_agents.load_torchscript(path) if found == "torchscript" else torch_agents.load_pickled_module(path, trust)
    if observation is None:
        first = torch_agents.first_linear(module)
        if first is None:
            raise AgentError(f"{path}: the agent does not start with a linear layer, so its input shape is unknown. Give the environment (--env ENV_ID).")
        shape: tuple[int, ...] = (first[1],)
    else:
        shape = observation.shape
    reference = torch_agents.module_reference(module, path)
    reference(np.zeros((2, *shape), np.float32))  # a shape mismatch is reported here, plainly
    model = torch_agents.module_to_onnx(module, shape, path)
    encoder, head, layers = split_graph(model, spec.head, path)
    return BlackBox(found, path, sha256_file(path), encoder, head, layers, reference)
