"""Load any supported checkpoint into a `BlackBox`: detect the format, load safely, split at the head."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path
from typing import Any

from pwconvert.agents.blackbox import BlackBox, check_observation, check_spaces
from pwconvert.agents.formats import BY_NAME, FORMATS, LoadRequest, Probe
from pwconvert.agents.onnx_graph import LinearLayer
from pwconvert.errors import AgentError, NoLinearHead
from pwconvert.manifest import AgentSpec, EnvSpec
from pwconvert.manifest.preprocess import Plan
from pwconvert.manifest.preprocess import plan as _plan
from pwconvert.runtime import OUTPUTS
from pwconvert.runtime.integrity import BUNDLE_JSON
from pwconvert.spaces import ObservationSpace

__all__ = ["BlackBox", "LinearLayer", "SUPPORTED", "check_observation", "check_spaces", "detect_format", "load_black_box", "load_or_suggest"]

SUPPORTED = tuple(f.name for f in FORMATS)
_EXPECTED = (
    "Expected a TorchScript module (torch.jit.save), a torch.save'd module or state dict, a stable-baselines3 "
    "zip (model.save) or an ONNX model."
)


def detect_format(path: Path) -> str:
    """The checkpoint format, from the file's content (not its extension).

    A pwconvert bundle (its directory, or its model.onnx) and a pwconvert manifest are refused with what to pass
    instead: they are the natural mistakes when AGENT is typed after a `wrap`.
    """
    path = Path(path)
    if path.is_dir():
        if (path / BUNDLE_JSON).is_file():
            raise AgentError(f"{path}: this is a pwconvert bundle (a NAME.pwnet directory), not an agent. {_pass_the_source(path)}")
        raise AgentError(f"{path}: a directory, not an agent checkpoint file. {_EXPECTED}")
    if not path.is_file():
        raise AgentError(f"{path}: agent checkpoint not found. {_EXPECTED}")
    probe = Probe.of(path)
    found = next((f.name for f in FORMATS if f.recognise(probe)), None)
    if found == "onnx" and _is_bundle_graph(probe.onnx):
        bundle = path.parent if (path.parent / BUNDLE_JSON).is_file() else None
        where = f" (of the bundle {bundle})" if bundle is not None else ""
        raise AgentError(f"{path}: this is a pwconvert bundle's model.onnx{where}, not an agent. {_pass_the_source(bundle)}")
    if found is not None:
        return found
    if probe.zip_names is not None:
        raise AgentError(f"{path}: a zip archive, but not one pwconvert knows (found {', '.join(probe.zip_names[:4])}, ...). {_EXPECTED}")
    if looks_like_manifest(path):
        raise AgentError(f"{path}: this is a pwconvert manifest (YAML), not an agent checkpoint. Pass the agent checkpoint (wrap and compare take AGENT first, then MANIFEST).")
    shown = probe.head[:8].hex(" ") if probe.head else "nothing (the file is empty)"
    raise AgentError(f"{path}: not a checkpoint pwconvert recognises (it starts with {shown}). {_EXPECTED}")




def _is_bundle_graph(model: Any) -> bool:
    """A graph pwconvert exported: its metadata says so, or it has a bundle's three outputs."""
    if any(p.key == "pwconvert_bundle" for p in model.metadata_props):
        return True
    return [o.name for o in model.graph.output] == list(OUTPUTS)


def _pass_the_source(bundle: Path | None) -> str:
    """What to pass instead of a bundle: the checkpoint it was made from, as its bundle.json records it."""
    advice = "Pass the agent checkpoint the bundle was made from"
    if bundle is None:
        return f"{advice} (the source_agent field of the bundle's bundle.json records which file)."
    try:
        source = json.loads((bundle / BUNDLE_JSON).read_text())["source_agent"]
        return f"{advice}: {bundle / BUNDLE_JSON} records source_agent.file '{source['file']}' ({source['format']}, sha256 {source['sha256'][:12]}...)."
    except (OSError, ValueError, KeyError, TypeError):
        return f"{advice} (the source_agent field of {bundle / BUNDLE_JSON} records which file)."


def looks_like_manifest(path: Path) -> bool:
    """A text file with a top-level `pwconvert:` key, what every manifest starts with (or named .yaml/.yml)."""
    path = Path(path)
    if not path.is_file():
        return False
    if path.suffix.lower() in (".yaml", ".yml"):
        return True
    head = path.read_bytes()[: 1 << 16]
    if b"\x00" in head:
        return False
    text = head.decode(errors="replace")  # 64 KiB may end inside a character
    return re.search(r"^[\"']?pwconvert[\"']?[ \t]*:", text, re.MULTILINE) is not None


def load_black_box(
    path: str | Path,
    spec: AgentSpec,
    observation: ObservationSpace | None,
    trust: bool = False,
    vecnormalize: str | Path | None = None,
    env: EnvSpec | None = None,
) -> BlackBox:
    """Load `path` as the manifest says and split it into encoder and head (not yet checked on real states).

    `observation` is the environment's space; without it the input shape comes from the checkpoint.
    `vecnormalize` (SB3 only) is a VecNormalize.save() file whose statistics join the graph.
    `env`'s declared preprocessing (env.preprocess, env.stack order), if any, is composed in front of the agent's
    graph: the agent is loaded for the preprocessed view, and the black box takes `observation` as the env gives it.
    """
    plan = preprocessing_plan(env, observation) if env is not None and observation is not None else None
    if plan is not None:
        from pwconvert.agents.preprocess import with_preprocessing

        black_box = with_preprocessing(_load(path, spec, plan.view, trust, vecnormalize), plan)
    else:
        black_box = _load(path, spec, observation, trust, vecnormalize)
    known = black_box.details.get("algorithm") in VALUE_BASED
    black_box.q_values = spec.q_values if spec.q_values is not None else known
    return black_box


def check_vecnormalize(source: dict[str, Any], vecnormalize: str | Path | None, bundle: str | Path) -> None:
    """The agent a bundle is checked against must see the observations it saw at wrap time: the same VecNormalize
    statistics (bundle.json's source_agent.details.vecnormalize_sha256), or none when it was wrapped without."""
    from pwconvert.runtime.integrity import sha256_file

    recorded = (source.get("details") or {}).get("vecnormalize_sha256")
    if recorded and vecnormalize is None:
        raise AgentError(
            f"{bundle} was wrapped with VecNormalize statistics (sha256 {recorded[:12]}...); without them the agent sees other "
            "observations than it did then. Pass the same file as --vecnormalize."
        )
    if not recorded and vecnormalize is not None:
        raise AgentError(f"{bundle} was wrapped without VecNormalize statistics; leave --vecnormalize out, or wrap again with them.")
    if recorded and Path(vecnormalize).is_file():  # a missing file is load_vecnormalize's to report
        given = sha256_file(Path(vecnormalize))
        if given != recorded:
            raise AgentError(
                f"--vecnormalize {vecnormalize}: not the statistics {bundle} was wrapped with (its sha256 is {given[:12]}..., the bundle "
                f"records {recorded[:12]}...). Pass the file used at wrap time."
            )


def preprocessing_plan(env: EnvSpec, observation: ObservationSpace) -> Plan | None:
    """env.preprocess and env.stack checked against the environment's observations (None: none declared)."""
    return _plan(env.preprocess, env.stack, observation)


VALUE_BASED = ("DQN", "QR-DQN")
"""stable-baselines3 algorithms whose outputs are action values."""


def _load(path: str | Path, spec: AgentSpec, observation: ObservationSpace | None, trust: bool, vecnormalize: str | Path | None) -> BlackBox:
    path = Path(path)
    found = detect_format(path)
    if spec.format != "auto" and spec.format != found:
        raise AgentError(f"{path}: agent.format is '{spec.format}' but the file's content is a {found} checkpoint. Set agent.format to '{found}' or 'auto'.")
    if spec.batchnorm == "per_state" and found != "torch":
        raise AgentError(
            f"{path}: agent.batchnorm: per_state needs the agent as a Python torch module (a state dict with agent.factory, "
            f"or a pickled module), whose BatchNorm layers pwconvert replaces for export; this is a {found} checkpoint. "
            "Save the module's state_dict and name its factory, or use agent.batchnorm: running."
        )
    if vecnormalize is not None and found != "sb3":
        raise AgentError(f"--vecnormalize applies to stable-baselines3 zips; {path} is a {found} checkpoint. Fold the normalisation into the agent instead.")
    return BY_NAME[found].load(LoadRequest(path, found, spec, observation, trust, Path(vecnormalize) if vecnormalize is not None else None))


def load_or_suggest(
    path: str | Path, spec: AgentSpec, observation: ObservationSpace | None, trust: bool = False, env: EnvSpec | None = None,
    vecnormalize: str | Path | None = None,
) -> tuple[BlackBox, str | None]:
    """For `inspect` and `init`: the black box as `spec` says, or, when it has no final linear layer and names
    neither agent.head nor agent.latent, split at the suggested latent (returned, for the user to confirm); `env`'s
    declared preprocessing, if any, is composed in front (as in load_black_box)."""
    try:
        return load_black_box(path, spec, observation, trust, vecnormalize, env=env), None
    except NoLinearHead as exc:
        if exc.suggestion is None or spec.head is not None or spec.latent is not None:  # latent: a layer or {output: N}
            raise
        return load_black_box(path, replace(spec, latent=exc.suggestion), observation, trust, vecnormalize, env=env), exc.suggestion
