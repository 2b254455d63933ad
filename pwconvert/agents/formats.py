"""The checkpoint formats pwconvert reads: how each is recognised from a file's content, and which loader reads it.

A new format is a loader in this package (a function LoadRequest -> BlackBox) and one Format entry in FORMATS;
schemas/manifest.schema.json lists the names for `agent.format` (tests/test_agents.py checks the two agree).
"""

from __future__ import annotations

import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from importlib import import_module
from pathlib import Path
from typing import Any

from pwconvert.agents.blackbox import BlackBox
from pwconvert.errors import AgentError
from pwconvert.manifest import AgentSpec
from pwconvert.spaces import ObservationSpace


@dataclass(frozen=True)
class LoadRequest:
    path: Path
    format: str
    spec: AgentSpec
    observation: ObservationSpace | None
    """The environment's space; None: the input shape comes from the checkpoint."""
    trust: bool = False
    """May a pickle be unpickled (runs code from the file)?"""
    vecnormalize: Path | None = None


@dataclass
class Probe:
    """What recognition looks at, read once: the zip's member names (None: not a zip), the first bytes, the ONNX model."""

    path: Path
    zip_names: list[str] | None = field(default=None)
    head: bytes = b""

    @classmethod
    def of(cls, path: Path) -> Probe:
        names = None
        if zipfile.is_zipfile(path):
            try:
                with zipfile.ZipFile(path) as archive:
                    names = archive.namelist()
                    start = min((info.header_offset for info in archive.infolist()), default=0)
            except zipfile.BadZipFile as exc:
                raise AgentError(f"{path}: a damaged zip archive ({exc}). Re-save the checkpoint.") from exc
            if start > 0:  # the end record found is an inner archive's: the outer one was cut short
                raise AgentError(
                    f"{path}: a damaged zip archive: the only archive whose end can be found starts at byte {start}, inside the "
                    "file, as when a zip that holds another zip (an SB3 zip's policy.pth, a TorchScript archive) is cut short. "
                    "Copy or save the checkpoint again."
                )
        return cls(path, names, path.read_bytes()[:64])

    def has(self, predicate: Callable[[str], bool]) -> bool:
        return self.zip_names is not None and any(predicate(name) for name in self.zip_names)

    @cached_property
    def onnx(self) -> Any:
        """The ONNX model (without external data), or None when the bytes are not one with a graph."""
        if self.zip_names is not None or self.head.startswith(PICKLE_PROTOCOL_MARK):
            return None
        import onnx

        try:
            model = onnx.load(str(self.path), load_external_data=False)
        except Exception:  # noqa: BLE001 - protobuf raises DecodeError and others for non-ONNX bytes
            return None
        return model if len(model.graph.node) > 0 else None


PICKLE_PROTOCOL_MARK = b"\x80"


@dataclass(frozen=True)
class Format:
    name: str
    recognise: Callable[[Probe], bool]
    loader: str
    """"module:function", imported when used: torch and onnx take seconds to import."""

    def load(self, request: LoadRequest) -> BlackBox:
        module, function = self.loader.split(":")
        return getattr(import_module(module), function)(request)


FORMATS: tuple[Format, ...] = (
    Format("sb3", lambda p: p.has(lambda n: n == "policy.pth") and p.has(lambda n: n == "data"), "pwconvert.agents.sb3:load_sb3"),
    Format("torchscript", lambda p: p.has(lambda n: "/code/" in n) and p.has(lambda n: n.endswith("constants.pkl")), "pwconvert.agents.torch_agents:load_torch_black_box"),
    Format("torch", lambda p: p.has(lambda n: n.endswith("data.pkl")) or p.head.startswith(PICKLE_PROTOCOL_MARK), "pwconvert.agents.torch_agents:load_torch_black_box"),
    Format("onnx", lambda p: p.onnx is not None, "pwconvert.agents.onnx_agent:load_onnx"),
)
"""In the order they are tried: a torch.save zip also holds data.pkl, so TorchScript is tried before it."""

BY_NAME = {f.name: f for f in FORMATS}
