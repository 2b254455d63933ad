"""Load any supported checkpoint into a `BlackBox`: detect the format, load safely, split at the head."""

from __future__ import annotations

import zipfile
from dataclasses import replace
from pathlib import Path

from pwconvert.agents.blackbox import BlackBox, check_observation, check_spaces
from pwconvert.agents.onnx_graph import LinearLayer
from pwconvert.errors import AgentError, NoLinearHead
from pwconvert.manifest import AgentSpec
from pwconvert.spaces import ObservationSpace

__all__ = ["BlackBox", "LinearLayer", "SUPPORTED", "check_observation", "check_spaces", "detect_format", "load_black_box", "load_or_suggest"]

SUPPORTED = ("torchscript", "torch", "sb3", "onnx")
_PICKLE_PROTOCOL_MARK = b"\x80"
_EXPECTED = (
    "Expected a TorchScript module (torch.jit.save), a torch.save'd module or state dict, a stable-baselines3 "
    "zip (model.save) or an ONNX model."
)


def detect_format(path: Path) -> str:
    """The checkpoint format, from the file's content (not its extension)."""
    path = Path(path)
    if not path.is_file():
        raise AgentError(f"{path}: agent checkpoint not found. {_EXPECTED}")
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
        raise AgentError(f"{path}: a zip archive, but not one pwconvert knows (found {', '.join(names[:4])}, ...). {_EXPECTED}")
    head = path.read_bytes()[:64]
    if head.startswith(_PICKLE_PROTOCOL_MARK):
        return "torch"  # torch.save in the legacy (non-zip) format
    if _looks_like_onnx(path):
        return "onnx"
    shown = head[:8].hex(" ") if head else "nothing (the file is empty)"
    raise AgentError(f"{path}: not a checkpoint pwconvert recognises (it starts with {shown}). {_EXPECTED}")


def _looks_like_onnx(path: Path) -> bool:
    import onnx

    try:
        return len(onnx.load(str(path), load_external_data=False).graph.node) > 0
    except Exception:  # noqa: BLE001 - protobuf raises DecodeError and others for non-ONNX bytes
        return False


def load_black_box(
    path: str | Path,
    spec: AgentSpec,
    observation: ObservationSpace | None,
    trust: bool = False,
    vecnormalize: str | Path | None = None,
) -> BlackBox:
    """Load `path` as the manifest says and split it into encoder and head (not yet checked on real states).

    `observation` is the environment's space; without it the input shape comes from the checkpoint.
    `vecnormalize` (SB3 only) is a VecNormalize.save() file whose statistics join the graph.
    """
    black_box = _load(path, spec, observation, trust, vecnormalize)
    known = black_box.details.get("algorithm") in VALUE_BASED
    black_box.q_values = spec.q_values if spec.q_values is not None else known
    return black_box


VALUE_BASED = ("DQN", "QR-DQN")
"""stable-baselines3 algorithms whose outputs are action values."""


def _load(path: str | Path, spec: AgentSpec, observation: ObservationSpace | None, trust: bool, vecnormalize: str | Path | None) -> BlackBox:
    path = Path(path)
    found = detect_format(path)
    if spec.format != "auto" and spec.format != found:
        raise AgentError(f"{path}: agent.format is '{spec.format}' but the file's content is a {found} checkpoint. Set agent.format to '{found}' or 'auto'.")
    if vecnormalize is not None and found != "sb3":
        raise AgentError(f"--vecnormalize applies to stable-baselines3 zips; {path} is a {found} checkpoint. Fold the normalisation into the agent instead.")
    if found == "sb3":
        from pwconvert.agents.sb3 import load_sb3

        return load_sb3(path, spec, observation, Path(vecnormalize) if vecnormalize is not None else None)
    if found == "onnx":
        from pwconvert.agents.onnx_agent import load_onnx

        return load_onnx(path, spec, observation)
    from pwconvert.agents.torch_agents import load_torch_black_box

    return load_torch_black_box(path, found, spec, observation, trust)


def load_or_suggest(path: str | Path, spec: AgentSpec, observation: ObservationSpace | None, trust: bool = False) -> tuple[BlackBox, str | None]:
    """For `inspect` and `init`: the black box as `spec` says, or, when it has no final linear layer and names
    neither agent.head nor agent.latent, split at the suggested latent (returned, for the user to confirm)."""
    try:
        return load_black_box(path, spec, observation, trust), None
    except NoLinearHead as exc:
        if exc.suggestion is None or spec.head is not None or spec.latent is not None:
            raise
        return load_black_box(path, replace(spec, latent=exc.suggestion), observation, trust), exc.suggestion
