"""stable-baselines3 zips (PPO, A2C, DQN, SAC, TD3; sb3-contrib's QR-DQN, TQC, TRPO, ARS; MlpPolicy and CnnPolicy), rebuilt without unpickling.

A zip holds `data` (JSON whose non-JSON values are base64 cloudpickle, each with readable fields beside it) and
`policy.pth` (a state dict). pwconvert reads only the readable JSON fields and loads `policy.pth` with
`weights_only=True`; no pickled object of the zip is ever executed. The actor is rebuilt in torch with SB3's
own module names, so its weights load strictly and its layers keep SB3's names (`action_net`, `actor.mu`):

    PPO, A2C   features -> mlp_extractor.policy_net -> action_net        (head: action_net)
    TRPO       as PPO (sb3-contrib's TRPO trains stable-baselines3's own ActorCriticPolicy)
    DQN        q_net.features_extractor -> q_net.q_net[:-1] -> q_net.q_net[-1]
    SAC        actor.features_extractor -> actor.latent_pi -> actor.mu, then tanh and unscaling
    TD3        actor.features_extractor -> actor.mu[:-2] -> actor.mu[-2], then tanh and unscaling
    QR-DQN     quantile_net.features_extractor -> quantile_net.quantile_net[:-1] -> quantile_net.quantile_net[-1],
               its n_quantiles * n_actions outputs folded into n_actions: the weights and biases averaged over
               the quantiles (predict's mean over quantiles is linear), then argmax
    TQC        as SAC (TQC differs from SAC in its critics only)
    ARS        features_extractor -> action_net[:-1] -> action_net[-1] (without its final Tanh, which becomes the
               squash, as TD3's); the linear policy's head takes the flattened observation itself as z

SB3's pre-processing (VecNormalize statistics, channel-first transposition, division of pixels by 255,
flattening) is part of the rebuilt module and so of the exported graph.
"""

from __future__ import annotations

import json
import re
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from pwconvert.agents.blackbox import BlackBox, check_observation
from pwconvert.agents.formats import LoadRequest
from pwconvert.agents.safe_pickle import load_vecnormalize
from pwconvert.agents.torch_agents import black_box_from_module, load_weights
from pwconvert.errors import AgentError
from pwconvert.runtime.integrity import sha256_file
from pwconvert.spaces import ActionSpace, ObservationSpace

FAMILIES = {
    "stable_baselines3.common.policies": "actor-critic (PPO/A2C)",
    "stable_baselines3.dqn.policies": "DQN",
    "stable_baselines3.sac.policies": "SAC",
    "stable_baselines3.td3.policies": "TD3",
    "sb3_contrib.qrdqn.policies": "QR-DQN",
    "sb3_contrib.tqc.policies": "TQC",
    "sb3_contrib.ars.policies": "ARS",
}
SUPPORTED = "stable-baselines3's PPO, A2C, DQN, SAC and TD3 policies and sb3-contrib's QR-DQN, TQC, TRPO and ARS policies"
ACTIVATIONS = {"ReLU": nn.ReLU, "Tanh": nn.Tanh, "ELU": nn.ELU, "LeakyReLU": nn.LeakyReLU, "SiLU": nn.SiLU, "GELU": nn.GELU, "Sigmoid": nn.Sigmoid}
DEFAULT_ACTIVATION = {"actor-critic (PPO/A2C)": nn.Tanh, "DQN": nn.ReLU, "SAC": nn.ReLU, "TD3": nn.ReLU, "QR-DQN": nn.ReLU, "TQC": nn.ReLU, "ARS": nn.ReLU}
NATURE_CNN = ((8, 4), (4, 2), (3, 1))  # (kernel, stride) of NatureCNN's three convolutions


def read_zip(path: Path) -> tuple[dict[str, Any], dict[str, torch.Tensor], str]:
    """(data JSON, policy state dict, SB3 version) from the zip, touching no pickle."""
    try:
        return _read_zip(path)
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, NotImplementedError) as exc:
        raise AgentError(f"{path}: the stable-baselines3 zip is damaged ({exc}). Save the model again with model.save().") from exc


def _read_zip(path: Path) -> tuple[dict[str, Any], dict[str, torch.Tensor], str]:
    with zipfile.ZipFile(path) as archive:
        names = set(archive.namelist())
        missing = {"data", "policy.pth"} - names
        if missing:
            raise AgentError(f"{path}: not a stable-baselines3 zip: it lacks {', '.join(sorted(missing))}. Save the model with model.save().")
        try:
            data = json.loads(archive.read("data"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise AgentError(f"{path}: the zip's 'data' entry is not JSON ({exc}); the file is damaged. Save the model again.") from exc
        policy = archive.read("policy.pth")
        version = archive.read("_stable_baselines3_version").decode(errors="replace").strip() if "_stable_baselines3_version" in names else "unknown"
    try:
        state = load_weights(policy, f"{path}:policy.pth")
    except Exception as exc:  # noqa: BLE001 - pickle.UnpicklingError: not a plain state dict
        raise AgentError(f"{path}: policy.pth is not a plain state dict (it holds pickled objects), so pwconvert will not load it. Re-save the model with stable-baselines3 2.x.") from exc
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise AgentError(f"{path}: policy.pth does not hold a state dict of tensors.")
    return data, state, version


def _readable(data: dict[str, Any], key: str) -> dict[str, Any]:
    """A serialized entry's readable fields (or the plain JSON value itself)."""
    value = data.get(key)
    return value if isinstance(value, dict) else {}


def trained_in_vecnormalize(data: dict[str, Any], family: str) -> bool | None:
    """Whether an agent was trained inside VecNormalize (None: the zip cannot tell).

    PPO and A2C store `_last_original_obs` (the raw twin of the first observation of `learn`) only under
    VecNormalize. Off-policy algorithms always store it (the previous observation, without VecNormalize), so for
    them the zip does not tell.
    """
    if family != "actor-critic (PPO/A2C)":
        return None
    return data.get("_last_original_obs") is not None


def _parse_bounds(text: Any, shape: tuple[int, ...], fill: float) -> np.ndarray | None:
    """numpy's repr of a bounds array -> the array; None when numpy abbreviated it with '...'."""
    if not isinstance(text, str) or "..." in text:
        return None
    numbers = re.sub(r"[\[\]\n,]", " ", text).split()
    try:
        values = np.array([float(v) for v in numbers], np.float32)
    except ValueError:
        return None
    if values.size == 1:
        return np.full(shape, values[0], np.float32)
    return values.reshape(shape) if values.size == int(np.prod(shape)) else None


def declared_spaces(data: dict[str, Any], path: Path) -> tuple[ObservationSpace, ActionSpace]:
    """The spaces the model was trained on, from their readable JSON fields (bounds may be unknown: inf)."""
    obs, act = _readable(data, "observation_space"), _readable(data, "action_space")
    if "spaces.box.Box" not in str(obs.get(":type:")):
        raise AgentError(f"{path}: the model's observation space is {obs.get(':type:', 'unknown')}; pwconvert supports Box observations (not Dict or Discrete).")
    shape = tuple(int(d) for d in obs["_shape"])
    dtype = str(obs.get("dtype", "float32"))
    image_guess = dtype == "uint8" and len(shape) == 3
    low = _parse_bounds(obs.get("low"), shape, -np.inf)
    high = _parse_bounds(obs.get("high"), shape, np.inf)
    if low is None:  # abbreviated: an image space is 0..255, anything else is left unbounded
        low = np.zeros(shape, np.float32) if image_guess and str(obs.get("low", "")).lstrip("[ ").startswith("0") else np.full(shape, -np.inf, np.float32)
    if high is None:
        high = np.full(shape, 255, np.float32) if image_guess and str(obs.get("high", "")).lstrip("[ ").startswith("255") else np.full(shape, np.inf, np.float32)
    observation = ObservationSpace(shape, low, high, dtype)
    kind = str(act.get(":type:"))
    if "spaces.discrete.Discrete" in kind:
        return observation, ActionSpace("discrete", int(act["n"]), start=int(act.get("start", 0)))
    if "spaces.box.Box" in kind and len(act.get("_shape", [])) == 1:
        size = int(act["_shape"][0])
        a_low, a_high = _parse_bounds(act.get("low"), (size,), -np.inf), _parse_bounds(act.get("high"), (size,), np.inf)
        if a_low is None or a_high is None:
            raise AgentError(f"{path}: cannot read the action bounds from the zip's readable fields.")
        return observation, ActionSpace("box", size, low=a_low, high=a_high)
    raise AgentError(f"{path}: the model's action space is {kind}; pwconvert supports Discrete and 1-D Box actions.")


def _policy_options(data: dict[str, Any], family: str, path: Path, squashes: bool) -> tuple[type[nn.Module], bool, bool]:
    """(activation class, normalize_images, squash_output) from policy_kwargs' readable fields; `squashes`: the
    policy class's squash_output default."""
    kwargs = _readable(data, "policy_kwargs")
    extractor = kwargs.get("features_extractor_class")
    if extractor is not None and not any(name in str(extractor) for name in ("NatureCNN", "FlattenExtractor")):
        raise AgentError(f"{path}: the policy uses a custom features extractor ({extractor}); pwconvert rebuilds FlattenExtractor and NatureCNN only. Export the policy to ONNX or TorchScript instead.")
    activation = DEFAULT_ACTIVATION[family]
    if "activation_fn" in kwargs:
        found = re.search(r"activation\.(\w+)'", str(kwargs["activation_fn"]))
        if not found or found.group(1) not in ACTIVATIONS:
            raise AgentError(f"{path}: policy activation {kwargs['activation_fn']} is not one pwconvert rebuilds ({', '.join(ACTIVATIONS)}).")
        activation = ACTIVATIONS[found.group(1)]
    return activation, bool(kwargs.get("normalize_images", True)), bool(kwargs.get("squash_output", squashes))


def _linear_ars(data: dict[str, Any]) -> bool:
    """Whether the policy class is ARS's linear policy (named in its readable `__init__` field)."""
    init = re.search(r"function (\w+)\.__init__", str(_readable(data, "policy_class").get("__init__", "")))
    return init is not None and init.group(1) == "ARSLinearPolicy"


class Preprocess(nn.Module):
    """SB3's observation pipeline: VecNormalize statistics, HWC -> CHW, pixels / 255, then float."""

    def __init__(self, vecnormalize: dict[str, Any] | None, transpose: bool, scale_pixels: bool) -> None:
        super().__init__()
        self.normalize = vecnormalize is not None
        if vecnormalize is not None:
            self.register_buffer("mean", torch.as_tensor(vecnormalize["mean"], dtype=torch.float32), persistent=False)
            std = np.sqrt(vecnormalize["var"] + vecnormalize["epsilon"])
            self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32), persistent=False)
            self.clip = float(vecnormalize["clip_obs"])
        self.transpose = transpose
        self.scale_pixels = scale_pixels

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if self.normalize:
            obs = torch.clamp((obs - self.mean) / self.std, -self.clip, self.clip)
        if self.transpose:
            obs = obs.permute(0, 3, 1, 2)  # (B, H, W, C) -> (B, C, H, W)
        if self.scale_pixels:
            obs = obs / 255.0
        return obs


class NatureCNN(nn.Module):
    """SB3's NatureCNN (the CnnPolicy default): three convolutions and one linear layer, ReLU throughout."""

    def __init__(self, state: dict[str, torch.Tensor], prefix: str) -> None:
        super().__init__()
        convs = []
        for (kernel, stride), index in zip(NATURE_CNN, (0, 2, 4)):
            weight = state[f"{prefix}.cnn.{index}.weight"]
            if tuple(weight.shape[2:]) != (kernel, kernel):
                raise ValueError(f"{prefix}.cnn.{index} has kernel {tuple(weight.shape[2:])}, not NatureCNN's {kernel}")
            convs += [nn.Conv2d(weight.shape[1], weight.shape[0], kernel, stride), nn.ReLU()]
        self.cnn = nn.Sequential(*convs, nn.Flatten())
        linear = state[f"{prefix}.linear.0.weight"]
        self.linear = nn.Sequential(nn.Linear(linear.shape[1], linear.shape[0]), nn.ReLU())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.linear(self.cnn(obs))


def _features(state: dict[str, torch.Tensor], prefix: str, path: Path) -> nn.Module:
    if f"{prefix}.cnn.0.weight" in state:
        try:
            return NatureCNN(state, prefix)
        except (KeyError, ValueError) as exc:
            raise AgentError(f"{path}: '{prefix}' looks like a CNN but not SB3's NatureCNN ({exc}); pwconvert rebuilds NatureCNN only.") from exc
    if any(k.startswith(prefix + ".") for k in state):
        raise AgentError(f"{path}: '{prefix}' is a custom features extractor; pwconvert rebuilds FlattenExtractor and NatureCNN only.")
    return nn.Flatten()


def _mlp(state: dict[str, torch.Tensor], prefix: str, activation: type[nn.Module], trailing: bool) -> nn.Sequential:
    """Linear layers at SB3's indices 0, 2, 4, ... with the activation between them (and after the last)."""
    indices = sorted(int(m.group(1)) for k in state if (m := re.fullmatch(re.escape(prefix) + r"\.(\d+)\.weight", k)))
    layers: list[nn.Module] = []
    for n, index in enumerate(indices):
        weight = state[f"{prefix}.{index}.weight"]
        while len(layers) < index:
            layers.append(activation())
        layers.append(nn.Linear(weight.shape[1], weight.shape[0], bias=f"{prefix}.{index}.bias" in state))
        if trailing or n < len(indices) - 1:
            layers.append(activation())
    return nn.Sequential(*layers)


class _Node(nn.Module):
    """A named container, so rebuilt modules carry SB3's parameter names."""


class ActorCriticActor(nn.Module):
    def __init__(self, state: dict[str, torch.Tensor], pre: Preprocess, activation: type[nn.Module], path: Path) -> None:
        super().__init__()
        self.preprocess = pre
        self.extractor_name = "pi_features_extractor" if any(k.startswith("pi_features_extractor.") for k in state) else "features_extractor"
        setattr(self, self.extractor_name, _features(state, self.extractor_name, path))
        self.mlp_extractor = _Node()
        self.mlp_extractor.policy_net = _mlp(state, "mlp_extractor.policy_net", activation, trailing=True)
        weight = state["action_net.weight"]
        self.action_net = nn.Linear(weight.shape[1], weight.shape[0])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        features = getattr(self, self.extractor_name)(self.preprocess(obs))
        return self.action_net(self.mlp_extractor.policy_net(features))


class DQNActor(nn.Module):
    def __init__(self, state: dict[str, torch.Tensor], pre: Preprocess, activation: type[nn.Module], path: Path) -> None:
        super().__init__()
        self.preprocess = pre
        self.q_net = _Node()
        self.q_net.features_extractor = _features(state, "q_net.features_extractor", path)
        self.q_net.q_net = _mlp(state, "q_net.q_net", activation, trailing=False)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.q_net.q_net(self.q_net.features_extractor(self.preprocess(obs)))


class QRDQNActor(nn.Module):
    """QR-DQN's quantile_net with its last layer already folded to n_actions outputs (see fold_quantiles)."""

    def __init__(self, state: dict[str, torch.Tensor], pre: Preprocess, activation: type[nn.Module], path: Path) -> None:
        super().__init__()
        self.preprocess = pre
        self.quantile_net = _Node()
        self.quantile_net.features_extractor = _features(state, "quantile_net.features_extractor", path)
        self.quantile_net.quantile_net = _mlp(state, "quantile_net.quantile_net", activation, trailing=False)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.quantile_net.quantile_net(self.quantile_net.features_extractor(self.preprocess(obs)))


def fold_quantiles(state: dict[str, torch.Tensor], n_actions: int, declared: Any, path: Path) -> tuple[dict[str, torch.Tensor], int]:
    """QR-DQN's last layer averaged over its quantiles, and the number of quantiles.

    predict() views the layer's outputs as (n_quantiles, n_actions), takes the mean over the quantiles and then
    the argmax; the mean of linear outputs is the output of the mean weights and biases, so the folded layer
    gives the agent's mean Q-values itself (the average is taken in float64, then stored as float32).
    """
    prefix = "quantile_net.quantile_net"
    indices = [int(m.group(1)) for k in state if (m := re.fullmatch(re.escape(prefix) + r"\.(\d+)\.weight", k))]
    if not indices:
        raise AgentError(f"{path}: policy.pth lacks '{prefix}' for a QR-DQN policy; the zip is damaged or not a QR-DQN model.")
    name = f"{prefix}.{max(indices)}"
    weight, bias = state[f"{name}.weight"], state.get(f"{name}.bias")
    if bias is None or weight.shape[0] % n_actions:
        raise AgentError(f"{path}: QR-DQN's last layer {name} has {weight.shape[0]} outputs, not n_quantiles x {n_actions} actions (with a bias).")
    n_quantiles = weight.shape[0] // n_actions
    if declared is not None and int(declared) != n_quantiles:
        raise AgentError(f"{path}: policy_kwargs declare {declared} quantiles, but {name} has {weight.shape[0]} outputs for {n_actions} actions.")
    folded = dict(state)
    folded[f"{name}.weight"] = weight.double().view(n_quantiles, n_actions, -1).mean(0).float()
    folded[f"{name}.bias"] = bias.double().view(n_quantiles, n_actions).mean(0).float()
    return folded, n_quantiles


class SACActor(nn.Module):
    def __init__(self, state: dict[str, torch.Tensor], pre: Preprocess, activation: type[nn.Module], path: Path) -> None:
        super().__init__()
        self.preprocess = pre
        self.actor = _Node()
        self.actor.features_extractor = _features(state, "actor.features_extractor", path)
        self.actor.latent_pi = _mlp(state, "actor.latent_pi", activation, trailing=True)
        weight = state["actor.mu.weight"]
        self.actor.mu = nn.Linear(weight.shape[1], weight.shape[0])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor.mu(self.actor.latent_pi(self.actor.features_extractor(self.preprocess(obs))))


class TD3Actor(nn.Module):
    """actor.mu without its final Tanh, which becomes the black box's squash (so the head is the last op)."""

    def __init__(self, state: dict[str, torch.Tensor], pre: Preprocess, activation: type[nn.Module], path: Path) -> None:
        super().__init__()
        self.preprocess = pre
        self.actor = _Node()
        self.actor.features_extractor = _features(state, "actor.features_extractor", path)
        self.actor.mu = _mlp(state, "actor.mu", activation, trailing=False)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor.mu(self.actor.features_extractor(self.preprocess(obs)))


class ARSActor(nn.Module):
    """ARS's action_net without its final Tanh, if any (squash_output: it becomes the black box's squash)."""

    def __init__(self, state: dict[str, torch.Tensor], pre: Preprocess, activation: type[nn.Module], path: Path) -> None:
        super().__init__()
        self.preprocess = pre
        self.features_extractor = _features(state, "features_extractor", path)
        self.action_net = _mlp(state, "action_net", activation, trailing=False)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.action_net(self.features_extractor(self.preprocess(obs)))


ACTORS = {"actor-critic (PPO/A2C)": ActorCriticActor, "DQN": DQNActor, "SAC": SACActor, "TD3": TD3Actor, "QR-DQN": QRDQNActor, "TQC": SACActor,
          "ARS": ARSActor}


@dataclass
class Rebuilt:
    """A zip's actor rebuilt in torch, with what the BlackBox needs to know about it."""

    actor: nn.Module
    family: str
    version: str
    declared_obs: ObservationSpace
    declared_act: ActionSpace
    activation: type[nn.Module]
    squash_output: bool
    preprocess: Preprocess
    cnn: bool
    n_quantiles: int | None = None  # QR-DQN: the quantiles folded into the head
    policy: str = "MlpPolicy"
    """The policy's name as SB3 offers it: MlpPolicy, CnnPolicy (NatureCNN) or ARS's LinearPolicy."""


def rebuild(path: Path, observation: ObservationSpace | None = None, vecnormalize: Path | None = None) -> Rebuilt:
    """The zip's actor, taking the environment's observations (None: the observations the model declares)."""
    data, state, version = read_zip(path)
    module_name = _readable(data, "policy_class").get("__module__")
    family = FAMILIES.get(str(module_name))
    if family is None:
        raise AgentError(f"{path}: policy class from '{module_name}' is not supported; pwconvert rebuilds {SUPPORTED}.")
    declared_obs, declared_act = declared_spaces(data, path)
    linear = family == "ARS" and _linear_ars(data)
    # ARS's MLP policy (ARSPolicy) squashes Box actions unless told otherwise; its linear policy and the rest do not
    activation, normalize_images, squash_output = _policy_options(data, family, path, squashes=family == "ARS" and not linear)
    if observation is not None:
        check_observation(declared_obs, observation, path, "the environment")
    env_obs = observation or declared_obs
    if vecnormalize is None and trained_in_vecnormalize(data, family):
        raise AgentError(
            f"{path}: this {family} agent was trained inside VecNormalize (its zip keeps the raw observation VecNormalize "
            "records), so its policy may expect normalised observations and act otherwise on the environment's own. Pass "
            "the file VecNormalize.save() wrote as --vecnormalize FILE (init, inspect, wrap, evaluate, validate --agent "
            "and compare take it); if it normalised rewards only (norm_obs=False), the file says so and nothing is applied."
        )
    stats = load_vecnormalize(vecnormalize, env_obs.shape) if vecnormalize is not None else None
    pre = Preprocess(stats, declared_obs.channels_last_of_me(env_obs.shape), scale_pixels=env_obs.is_image and normalize_images)
    n_quantiles = None
    if family == "QR-DQN":
        if not declared_act.discrete:
            raise AgentError(f"{path}: a QR-DQN policy with a {declared_act.kind} action space; QR-DQN acts on Discrete actions only.")
        state, n_quantiles = fold_quantiles(state, declared_act.size, _readable(data, "policy_kwargs").get("n_quantiles"), path)
    try:
        actor = ACTORS[family](state, pre, activation, path)
    except KeyError as exc:
        raise AgentError(f"{path}: policy.pth lacks {exc} for a {family} policy; the zip is damaged or from an unsupported SB3 version ({version}).") from exc
    used = {k: v for k, v in state.items() if k in actor.state_dict()}
    problems = actor.load_state_dict(used, strict=False)
    if problems.missing_keys:
        raise AgentError(f"{path}: policy.pth lacks {problems.missing_keys[:4]} for a {family} policy (SB3 {version}).")
    cnn = any(".cnn.0.weight" in k for k in state)
    policy = "CnnPolicy (NatureCNN)" if cnn else "LinearPolicy" if linear else "MlpPolicy"
    return Rebuilt(actor.eval(), family, version, declared_obs, declared_act, activation, squash_output, pre, cnn, n_quantiles, policy)


def load_sb3(request: LoadRequest) -> BlackBox:
    """Rebuild the zip's actor and split it; `observation` is the environment's space (None: as declared)."""
    path, spec, observation, vecnormalize = request.path, request.spec, request.observation, request.vecnormalize
    built = rebuild(path, observation, vecnormalize)
    squash = "tanh" if not built.declared_act.discrete and (built.family in ("SAC", "TD3", "TQC") or built.squash_output) else "identity"
    pre = built.preprocess
    steps = (("VecNormalize", pre.normalize), ("HWC->CHW", pre.transpose), ("/255", pre.scale_pixels), ("flatten", not built.cnn))
    details = {
        "algorithm": built.family,
        "sb3_version": built.version,
        "policy": built.policy,
        "activation": built.activation.__name__,
        "preprocessing": ", ".join(step for step, on in steps if on) or "none",
        "postprocessing": "argmax" if built.declared_act.discrete else ("tanh, unscale to bounds" if squash == "tanh" else "clip to bounds"),
    }
    if built.n_quantiles is not None:
        details["postprocessing"] = f"mean over {built.n_quantiles} quantiles (folded into the head's weights), argmax"
    if vecnormalize is not None:
        details["vecnormalize_sha256"] = sha256_file(vecnormalize)
    obs_shape = (observation or built.declared_obs).shape
    return black_box_from_module(
        built.actor, obs_shape, "sb3", path, spec.head, spec.latent, squash=squash, rescale=squash == "tanh",
        observation_space=built.declared_obs, action_space=built.declared_act, details=details,
    )
