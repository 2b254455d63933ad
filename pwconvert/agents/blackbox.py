"""The one interface every checkpoint format is loaded into: encoder, head, and the agent's own output.

The encoder is an ONNX graph (obs -> z) whatever the source format, so latents are computed with onnxruntime
during collection and the same subgraph is reused, unchanged, in the exported bundle.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx

from pwconvert.actions import ActionMap
from pwconvert.agents.onnx_graph import LATENT, LinearLayer, extract_encoder, final_linear, linear_layers, producer_of
from pwconvert.errors import AgentError, EnvironmentSpecError
from pwconvert.runtime import make_session, run_chunked
from pwconvert.spaces import ActionSpace, ObservationSpace

HEAD_OUTPUT = "pwconvert_head_output"
# Split check: head(f_enc(s)) against the agent's own output on real states.
SPLIT_RTOL = 1e-4
SPLIT_ATOL = 1e-4


@dataclass
class BlackBox:
    """A trained agent split as `pi(s) = W f_enc(s) + b`."""

    format: str
    path: Path
    sha256: str
    encoder: onnx.ModelProto
    """obs (float32, [batch, *obs_shape]) -> z (float32, [batch, L])."""
    head: LinearLayer
    layers: list[LinearLayer]
    """Every linear layer found, for messages and `inspect`."""
    reference: Callable[[np.ndarray], np.ndarray]
    """The agent's own forward pass (obs batch -> output), used only to check the split."""
    squash: str = "identity"
    """What the agent applies to its head output before acting (SB3 SAC/TD3: tanh)."""
    rescale: bool = False
    """Whether the agent maps [-1, 1] onto the action bounds (SB3 SAC/TD3)."""
    observation_space: ObservationSpace | None = None
    """The observation space the checkpoint declares (SB3), else None: the environment's is used."""
    action_space: ActionSpace | None = None
    """The action space the checkpoint declares (SB3), else None."""
    details: dict[str, str] = field(default_factory=dict)
    """Format-specific facts for `inspect` (algorithm, policy, preprocessing)."""
    _session: object = field(default=None, repr=False)

    @property
    def latent_size(self) -> int:
        return int(self.head.weight.shape[1])

    @property
    def output_size(self) -> int:
        return int(self.head.weight.shape[0])

    def _run(self, obs: np.ndarray, outputs: list[str]) -> list[np.ndarray]:
        """The encoder with the head appended (outputs z and W z + b), in one onnxruntime call."""
        if self._session is None:
            graph = onnx.ModelProto()
            graph.CopyFrom(self.encoder)
            graph.graph.initializer.extend([
                onnx.numpy_helper.from_array(self.head.weight, "pwconvert_head_weight"),
                onnx.numpy_helper.from_array(self.head.bias, "pwconvert_head_bias"),
            ])
            graph.graph.node.append(onnx.helper.make_node("Gemm", [LATENT, "pwconvert_head_weight", "pwconvert_head_bias"], [HEAD_OUTPUT], transB=1))
            graph.graph.output.append(onnx.helper.make_tensor_value_info(HEAD_OUTPUT, onnx.TensorProto.FLOAT, ["batch", self.output_size]))
            self._session = make_session(graph.SerializeToString())
        return run_chunked(self._session, outputs, obs)

    def latents(self, obs: np.ndarray) -> np.ndarray:
        """z = f_enc(obs) for a batch, with onnxruntime."""
        return self._run(obs, [LATENT])[0]

    def head_outputs(self, z: np.ndarray) -> np.ndarray:
        """W z + b: the black box's output from its latent."""
        return z @ self.head.weight.T + self.head.bias

    def action_map(self, space: ActionSpace) -> ActionMap:
        """How this agent turns head outputs into actions of `space`."""
        return ActionMap(space, self.squash, self.rescale)

    def act(self, obs: np.ndarray, actions: ActionMap) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The black box's own env actions for a batch, with its latents and outputs (a rollout Policy)."""
        z, y = self._run(obs, [LATENT, HEAD_OUTPUT])
        return actions.black_box_actions(y), {"latents": z, "outputs": y}

    def verify_split(self, obs: np.ndarray, where: str) -> float:
        """Check on real states that head(f_enc(s)) equals the agent's output; return the max difference."""
        expected = np.asarray(self.reference(obs), dtype=np.float32)
        got = self._run(obs, [HEAD_OUTPUT])[0]
        if expected.shape != got.shape:
            raise AgentError(
                f"{self.path}: the agent outputs shape {tuple(expected.shape)} but its final linear layer "
                f"'{self.head.name}' gives {tuple(got.shape)}. {self.candidates_text()}"
            )
        diff = float(np.max(np.abs(expected - got))) if expected.size else 0.0
        if not np.allclose(got, expected, rtol=SPLIT_RTOL, atol=SPLIT_ATOL):
            raise AgentError(
                f"{self.path}: head(f_enc(s)) does not reproduce the agent's output on {len(obs)} real states of "
                f"{where} (max |difference| {diff:.3g}, tolerance {SPLIT_ATOL:g} + {SPLIT_RTOL:g}*|output|), so "
                f"'{self.head.name}' is not the layer that produces the output. {self.candidates_text()}"
            )
        return diff

    def candidates_text(self) -> str:
        return (
            f"Linear layers found: {layer_list(self.layers)}. Name the final one in the manifest as agent.head, and make sure the "
            "agent's forward returns that layer's output unchanged (no softmax, tanh or scaling after it)."
        )


def layer_list(layers: list[LinearLayer]) -> str:
    """`'body.0' (4 -> 64), 'head' (64 -> 2)`, for messages."""
    return ", ".join(f"'{layer.name}' ({layer.shape})" for layer in layers) or "none"


def split_graph(model: onnx.ModelProto, head_name: str | None, path: Path) -> tuple[onnx.ModelProto, LinearLayer, list[LinearLayer]]:
    """Find the final linear layer (checking it against the manifest's agent.head) and cut out the encoder."""
    layers = linear_layers(model)
    head = final_linear(model, layers)
    found = layer_list(layers)
    if head is None:
        op, node = producer_of(model, model.graph.output[0].name)
        raise AgentError(
            f"{path}: the agent's output is produced by a {op} operation ('{node}'), not by a linear layer, so it "
            f"cannot be split as W f_enc(s) + b. Linear layers found: {found}. Make the agent's forward return the "
            "final nn.Linear's output (apply softmax, tanh or scaling outside the module)."
        )
    if head_name is not None and head_name != head.name:
        known = {layer.name for layer in layers}
        what = "is a linear layer but not the final one" if head_name in known else "is not a linear layer of this agent"
        raise AgentError(
            f"{path}: agent.head is '{head_name}', which {what}; the agent's output comes from '{head.name}' "
            f"({head.shape}). Linear layers found: {found}. Set agent.head to '{head.name}' or leave it null."
        )
    return extract_encoder(model, head.input), head, layers


def check_observation(declared: ObservationSpace, observation: ObservationSpace, path: Path, env_id: str) -> None:
    """The environment's observations must be the checkpoint's (or their channels-last form)."""
    if observation.shape != declared.shape and not declared.channels_last_of_me(observation.shape):
        raise EnvironmentSpecError(
            f"{path}: the agent was trained on observations of shape {declared.shape}, but {env_id} gives "
            f"{observation.shape}. Check env.id and env.kwargs (and the wrappers the agent was trained with)."
        )


def check_spaces(black_box: BlackBox, observation: ObservationSpace, action_space: ActionSpace, env_id: str) -> None:
    """Where the checkpoint declares its spaces (SB3), they must be the environment's."""
    declared, acts = black_box.observation_space, black_box.action_space
    if declared is not None:
        check_observation(declared, observation, black_box.path, env_id)
    if acts is not None:
        same = acts.kind == action_space.kind and acts.size == action_space.size and acts.start == action_space.start
        if same and not acts.discrete:
            same = np.allclose(acts.low, action_space.low) and np.allclose(acts.high, action_space.high)
        if not same:
            raise EnvironmentSpecError(f"{black_box.path}: the agent was trained on actions {acts.to_json()}, but {env_id} has {action_space.to_json()}. Check env.id and env.kwargs.")
