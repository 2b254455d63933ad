"""The one interface every checkpoint format is loaded into: encoder, the rest of the agent, and its own output.

The encoder is an ONNX graph (obs -> z) whatever the source format, so latents are computed with onnxruntime
during collection and the same subgraph is reused, unchanged, in the exported bundle. The wrapper imitates the
agent's action, so what the agent does after z (one linear layer by default; any computation with
`agent.latent`) only has to run, as part of the agent's own graph, to label states.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx

from pwconvert.agents.onnx_graph import (
    LATENT,
    LatentCandidate,
    LinearLayer,
    expose_latent,
    extract_encoder,
    final_linear,
    find_latent,
    latent_candidates,
    linear_layers,
    producer_of,
    suggest_latent,
)
from pwconvert.errors import AgentError, EnvironmentSpecError, NoLinearHead
from pwconvert.pipeline.actions import ActionMap
from pwconvert.runtime.sessions import make_session, run_chunked
from pwconvert.spaces import ActionSpace, ObservationSpace

HEAD_OUTPUT = "pwconvert_head_output"
# Split check: the split graph's output against the agent's own forward pass on real states.
SPLIT_RTOL = 1e-4
SPLIT_ATOL = 1e-4


@dataclass(frozen=True)
class Split:
    """Where an agent's graph is cut: z is `latent`'s output; `graph` is the whole agent with z exposed."""

    encoder: onnx.ModelProto
    """obs (float32, [batch, *obs_shape]) -> z (float32, [batch, L])."""
    graph: onnx.ModelProto
    """obs -> (z, the agent's output): one onnxruntime call labels a state and gives its latent."""
    latent: str
    """What z is: the input of the head layer, or the output of the module (tensor) named in agent.latent."""
    head: LinearLayer | None
    """The final linear layer, when the agent is split as `W z + b`; None when split at agent.latent."""
    layers: list[LinearLayer]
    """Every linear layer found, for messages and `inspect`."""
    candidates: list[LatentCandidate]
    """Every module whose output could be z, for messages and `inspect`."""


@dataclass
class BlackBox:
    """A trained agent split into an encoder `f_enc(s) = z` and the rest of its computation."""

    format: str
    path: Path
    sha256: str
    split: Split
    reference: Callable[[np.ndarray], np.ndarray]
    """The agent's own forward pass (obs batch -> output), used only to check the split."""
    squash: str = "identity"
    """What the agent applies to its output before acting (SB3 SAC/TD3: tanh)."""
    rescale: bool = False
    """Whether the agent maps [-1, 1] onto the action bounds (SB3 SAC/TD3)."""
    observation_space: ObservationSpace | None = None
    """The observation space the checkpoint declares (SB3), else None: the environment's is used."""
    action_space: ActionSpace | None = None
    """The action space the checkpoint declares (SB3), else None."""
    details: dict[str, str] = field(default_factory=dict)
    """Format-specific facts for `inspect` (algorithm, policy, preprocessing)."""
    q_values: bool = False
    """Whether the agent's outputs are action values (DQN family): fidelity is then also measured up to near-ties."""
    other_batchnorm: Callable[[np.ndarray], np.ndarray] | None = None
    """The agent's output with its BatchNorm layers in the other mode (per state when the black box uses running
    statistics, and the reverse), where both are possible: how often the two agree is worth knowing."""
    factory: dict | None = None
    """For a state dict: the factory that built the module (name, kwargs, source file, its directory and sha256)."""
    batchnorm_check: dict | None = None
    """Set by wrap: how often running and per-state BatchNorm statistics give the same action on collected states."""
    _session: object = field(default=None, repr=False)
    _sizes: tuple[int, int] | None = field(default=None, repr=False)

    @property
    def encoder(self) -> onnx.ModelProto:
        return self.split.encoder

    @property
    def head(self) -> LinearLayer | None:
        return self.split.head

    @property
    def layers(self) -> list[LinearLayer]:
        return self.split.layers

    @property
    def latent_size(self) -> int:
        return self._probe_sizes()[0]

    @property
    def output_size(self) -> int:
        return self._probe_sizes()[1]

    def _probe_sizes(self) -> tuple[int, int]:
        """(latent size, output size), from one run of the graph on zero observations."""
        if self._sizes is None:
            dims = self.encoder.graph.input[0].type.tensor_type.shape.dim[1:]  # the environment's layout, as exported
            shape = tuple(d.dim_value or 1 for d in dims)
            z, y = self._run(np.zeros((2, *shape), np.float32), [LATENT, HEAD_OUTPUT])
            self._sizes = (int(z.shape[1]), int(np.prod(y.shape[1:])))
        return self._sizes

    def _run(self, obs: np.ndarray, outputs: list[str]) -> list[np.ndarray]:
        """The agent's graph (z and its output) in one onnxruntime call."""
        if self._session is None:
            self._session = make_session(self.split.graph.SerializeToString())
        return run_chunked(self._session, outputs, obs)

    def latents(self, obs: np.ndarray) -> np.ndarray:
        """z = f_enc(obs) for a batch, with onnxruntime."""
        return self._run(obs, [LATENT])[0]

    def outputs(self, obs: np.ndarray) -> np.ndarray:
        """The agent's own output (logits, Q-values, action means) for a batch."""
        return self._run(obs, [HEAD_OUTPUT])[0]

    def values_to_learn(self, outputs: np.ndarray) -> np.ndarray | None:
        """`outputs` (the agent's, on some states) where they are action values the wrapper's heads learn: a value-based
        agent's; None for any other agent, whose action alone is learned."""
        return outputs if self.q_values else None

    def action_map(self, space: ActionSpace) -> ActionMap:
        """How this agent turns its outputs into actions of `space`."""
        return ActionMap(space, self.squash, self.rescale)

    def act(self, obs: np.ndarray, actions: ActionMap) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The black box's own env actions for a batch, with its latents and outputs (a rollout Policy)."""
        z, y = self._run(obs, [LATENT, HEAD_OUTPUT])
        return actions.black_box_actions(y), {"latents": z, "outputs": y}

    def verify_split(self, obs: np.ndarray, where: str) -> float:
        """Check on real states that the split graph gives the agent's own output; return the max difference."""
        expected = np.asarray(self.reference(obs), dtype=np.float32)
        got = self.outputs(obs)
        what = f"its final linear layer '{self.head.name}'" if self.head is not None else f"the graph split at agent.latent '{self.split.latent}'"
        if expected.shape != got.shape:
            raise AgentError(f"{self.path}: the agent outputs shape {tuple(expected.shape)} but {what} gives {tuple(got.shape)}. {self.candidates_text()}")
        diff = float(np.max(np.abs(expected - got))) if expected.size else 0.0
        if not np.allclose(got, expected, rtol=SPLIT_RTOL, atol=SPLIT_ATOL):
            cause = f"so '{self.head.name}' is not the layer that produces the output" if self.head is not None else "so the exported graph is not the agent's computation"
            raise AgentError(
                f"{self.path}: {what} does not reproduce the agent's output on {len(obs)} real states of {where} (max "
                f"|difference| {diff:.3g}, tolerance {SPLIT_ATOL:g} + {SPLIT_RTOL:g}*|output|), {cause}. {self.candidates_text()}"
            )
        return diff

    def candidates_text(self) -> str:
        return candidates_text(self.split.layers, self.split.candidates)

    def batchnorm_agreement(self, obs: np.ndarray, actions: ActionMap) -> float | None:
        """Share of `obs` on which the agent acts the same with running and with per-state BatchNorm statistics
        (None: the agent has no BatchNorm layer that can be per state)."""
        if self.other_batchnorm is None or len(obs) == 0:
            return None
        mine = actions.black_box_actions(self.outputs(obs))
        theirs = actions.black_box_actions(np.asarray(self.other_batchnorm(obs), np.float32))
        if actions.space.discrete:
            return float(np.mean(mine == theirs))
        scale = np.maximum(np.abs(mine), np.abs(theirs)).max() or 1.0
        return float(np.mean(np.all(np.abs(mine - theirs) <= 1e-2 * scale, axis=1)))


def layer_list(layers: list[LinearLayer]) -> str:
    """`'body.0' (4 -> 64), 'head' (64 -> 2)`, for messages."""
    return ", ".join(f"'{layer.name}' ({layer.shape})" for layer in layers) or "none"


def candidate_list(candidates: list[LatentCandidate]) -> str:
    """`'features' (64), 'features.0' (64)`, for messages."""
    return ", ".join(c.describe() for c in candidates) or "none"


def candidates_text(layers: list[LinearLayer], candidates: list[LatentCandidate]) -> str:
    return (
        f"Linear layers found: {layer_list(layers)}. Layers whose output can be the latent: {candidate_list(candidates)}. "
        "Name the final linear layer as agent.head (a linear layer before it makes z its input), or name the layer whose "
        "output is the latent as agent.latent (pwconvert then imitates the agent's action whatever it computes after that layer)."
    )


def _select_output(model: onnx.ModelProto, output: int | None, latent_output: int | None, path: Path) -> tuple[onnx.ModelProto, str | None]:
    """The graph with only the action output (graph output `output`) left, and the tensor of output `latent_output`."""
    names = [o.name for o in model.graph.output]
    for key, index in (("agent.output", output), ("agent.latent's output", latent_output)):
        if index is not None and not 0 <= index < len(names):
            raise AgentError(f"{path}: {key} is {index}, but the agent has {len(names)} output{'s' if len(names) > 1 else ''} ({', '.join(names)}). Use an index in 0..{len(names) - 1}.")
    chosen = output or 0
    if latent_output is not None and latent_output == chosen:
        raise AgentError(f"{path}: agent.latent {{output: {latent_output}}} is the output the action comes from (agent.output {chosen}); the latent must be another element of the forward's output.")
    latent = names[latent_output] if latent_output is not None else None
    if len(names) == 1:
        return model, latent
    trimmed = onnx.ModelProto()
    trimmed.CopyFrom(model)
    kept = [o for o in trimmed.graph.output if o.name == names[chosen]][:1]
    del trimmed.graph.output[:]
    trimmed.graph.output.extend(kept)
    return trimmed, latent


def split_agent(
    model: onnx.ModelProto, head_name: str | None, latent: str | dict[str, int] | None, path: Path, output: int | None = None
) -> Split:
    """Cut the agent's graph at agent.latent, at agent.head's input, or at its final linear layer.

    `output` selects the graph output the action comes from (a tuple-returning forward exports as several);
    `latent` is a layer (tensor) name or `{output: N}`, graph output N. A named head that is not the final linear
    layer is taken as it is: z is its input, and the rest of the agent is imitated as with agent.latent.
    """
    latent_output = int(latent["output"]) if isinstance(latent, dict) else None
    latent_name = latent if isinstance(latent, str) else None
    others = [(k, o.name) for k, o in enumerate(model.graph.output) if k != (output or 0)]
    model, output_tensor = _select_output(model, output, latent_output, path)
    layers = linear_layers(model)
    candidates = latent_candidates(model)
    if latent is not None and head_name is not None:
        shown = latent_name if latent_name is not None else f"{{output: {latent_output}}}"
        raise AgentError(f"{path}: the manifest gives both agent.head ('{head_name}') and agent.latent ('{shown}'); give one: agent.latent for any agent, agent.head for one whose output is a final linear layer.")
    if output_tensor is not None:
        described = f"output {latent_output} of the agent's forward"
        return Split(extract_encoder(model, output_tensor), expose_latent(model, output_tensor, HEAD_OUTPUT), described, None, layers, candidates)
    if latent_name is not None:
        tensor = find_latent(model, latent_name, candidates)
        if tensor is None:
            raise AgentError(f"{path}: agent.latent is '{latent_name}', which is not a layer of this agent. Layers whose output can be the latent: {candidate_list(candidates)}. Set agent.latent to one of them.")
        if tensor == model.graph.output[0].name:
            raise AgentError(f"{path}: agent.latent '{latent_name}' is the agent's output itself; name a layer before it, whose output the agent turns into its action. Candidates: {candidate_list(candidates)}.")
        return Split(extract_encoder(model, tensor), expose_latent(model, tensor, HEAD_OUTPUT), latent_name, None, layers, candidates)
    head = final_linear(model, layers)
    named = next((layer for layer in layers if layer.name == head_name), None) if head_name is not None else None
    if head_name is not None and named is None:
        raise AgentError(
            f"{path}: agent.head is '{head_name}', which is not a linear layer of this agent. Linear layers found: "
            f"{layer_list(layers)}. Set agent.head to one of them or leave it null, or name the layer whose output is the latent as agent.latent."
        )
    if named is not None and (head is None or named.name != head.name):
        return Split(extract_encoder(model, named.input), expose_latent(model, named.input, HEAD_OUTPUT), f"input of '{named.name}'", None, layers, candidates)
    if head is None:
        op, node = producer_of(model, model.graph.output[0].name)
        elements = [LatentCandidate(f"{{output: {k}}}", name, ()) for k, name in others]  # a tuple output's other elements
        suggestion = suggest_latent(model, [*candidates, *elements], layers)
        if suggestion is not None and suggestion in elements:
            hint = f" Element {suggestion.name[9:-1]} of the forward's output is what every path to the action passes through: try agent.latent: {suggestion.name}."
            suggested: str | dict[str, int] | None = {"output": int(suggestion.name[9:-1])}
        else:
            hint = f" The layer every path to the output passes through is '{suggestion.name}': try agent.latent: {suggestion.name}." if suggestion else ""
            suggested = suggestion.name if suggestion else None
        raise NoLinearHead(
            f"{path}: the agent's output is produced by a {op} operation ('{node}'), not by a linear layer, so it "
            f"cannot be split as W f_enc(s) + b on its own. {candidates_text(layers, candidates)}{hint}",
            suggested,
        )
    encoder = extract_encoder(model, head.input)
    return Split(encoder, _with_head(encoder, head), f"input of '{head.name}'", head, layers, candidates)


def _with_head(encoder: onnx.ModelProto, head: LinearLayer) -> onnx.ModelProto:
    """The encoder with the head appended: obs -> (z, W z + b)."""
    graph = onnx.ModelProto()
    graph.CopyFrom(encoder)
    graph.graph.initializer.extend([
        onnx.numpy_helper.from_array(head.weight, "pwconvert_head_weight"),
        onnx.numpy_helper.from_array(head.bias, "pwconvert_head_bias"),
    ])
    graph.graph.node.append(onnx.helper.make_node("Gemm", [LATENT, "pwconvert_head_weight", "pwconvert_head_bias"], [HEAD_OUTPUT], transB=1))
    graph.graph.output.append(onnx.helper.make_tensor_value_info(HEAD_OUTPUT, onnx.TensorProto.FLOAT, ["batch", int(head.weight.shape[0])]))
    return graph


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
