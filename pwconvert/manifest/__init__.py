"""The manifest: what to wrap and how, read from YAML, checked against `schemas/manifest.schema.json`.

Schema checks happen here; checks that need the environment or the agent (number of actions, observation
shape) happen where those are known, with the same kind of message.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import yaml

from pwconvert.errors import ManifestError
from pwconvert.manifest.preprocess import StackSpec, parse_steps, steps_to_json
from pwconvert.schema_validation import schema_problems

StateKind = Literal["select", "index", "file", "ideal"]
Activation = Literal["identity", "tanh", "sigmoid", "relu"]


@dataclass(frozen=True)
class AgentSpec:
    format: str = "auto"
    """auto | torch | torchscript | sb3 | onnx; auto detects the format from the file's content."""
    head: str | None = None
    """Module path of the final linear layer; found from the graph when None."""
    latent: str | dict[str, int] | None = None
    """The layer whose output is z (a module path; for ONNX agents a tensor or node name), or `{output: N}`: z is
    element N of the forward's tuple output (graph output N of an ONNX agent). With it the agent's output may be any
    computation on z (dueling, several branches, quantiles): the wrapper imitates the agent's action."""
    output: int | None = None
    """For a forward that returns a tuple (or list), or an ONNX graph with several outputs: the element (output) the
    action comes from. None: the forward must return one tensor (an ONNX agent's first output is used)."""
    factory: str | None = None
    """For a state dict: 'package.module:function' that builds the module the weights belong to."""
    factory_kwargs: dict[str, Any] | None = None
    """Keyword arguments the factory is called with (`{h: 84, w: 84, output_size: 6}`); None: no arguments."""
    batchnorm: str | None = None
    """running (None: not set, running): BatchNorm layers use their running statistics (eval mode); per_state: each
    state is normalised with its own statistics, as a module left in train mode does at batch size 1 (torch modules
    built in Python only)."""
    base_dir: Path | None = None
    """The manifest's directory, searched first for the factory's module."""
    q_values: bool | None = None
    """Whether the agent's outputs are action values (DQN family), for the near-tie agreement; None: known for SB3
    zips (DQN, QR-DQN), else taken as not."""
    expected_factory_sha256: str | None = None
    """When reloading a bundle's source agent: the sha256 the factory's source file had at wrap time (a changed
    factory is refused). Not a manifest key."""

    @property
    def latent_layer(self) -> str | None:
        """agent.latent when it names a layer (or tensor), else None."""
        return self.latent if isinstance(self.latent, str) else None

    @property
    def latent_output(self) -> int | None:
        """N of `agent.latent: {output: N}`, else None."""
        return int(self.latent["output"]) if isinstance(self.latent, dict) else None

    def to_json(self) -> dict[str, Any]:
        """The agent keys as the manifest gave them, for bundle.json (source_agent.spec)."""
        keys = ("format", "head", "latent", "output", "factory", "factory_kwargs", "batchnorm", "q_values")
        return {key: getattr(self, key) for key in keys}

    @classmethod
    def from_source(cls, source: dict[str, Any]) -> AgentSpec:
        """The spec that loads a bundle's source agent the way wrap did.

        A factory is looked for first in the directory wrap found it in (source_agent.factory.dir), then in the
        current directory; bundles from before source_agent.spec are reloaded from head/latent/details.
        """
        recorded = source.get("spec")
        factory = source.get("factory") or {}
        found_in = Path(factory["dir"]) if factory.get("dir") and Path(factory["dir"]).is_dir() else Path.cwd()
        if isinstance(recorded, dict):
            return cls(**{k: v for k, v in recorded.items() if k != "format"}, base_dir=found_in, expected_factory_sha256=factory.get("sha256"))
        head = source.get("head")
        return cls(
            head=head, latent=None if head else source.get("latent"), factory=(source.get("details") or {}).get("factory"),
            base_dir=found_in, q_values=source.get("q_values"),
        )


@dataclass(frozen=True)
class EnvSpec:
    id: str
    """A registered gymnasium id."""
    kwargs: dict[str, Any] = field(default_factory=dict)
    """Passed to gymnasium.make."""
    observation_labels: tuple[str, ...] = ()
    """Names of the observation features, for charts of prototype states."""
    wrappers: tuple[tuple[str, dict[str, Any]], ...] = ()
    """gymnasium observation wrappers applied after make, in order: (name, keyword arguments)."""
    preprocess: tuple[tuple[str, Any], ...] = ()
    """Declared per-frame steps (step name, value), run inside the bundle's graph (pwconvert/manifest/preprocess.py)."""
    stack: StackSpec | None = None
    """Frame stacking after the wrappers (FrameStackObservation), and the stack order the agent sees."""

    def to_json(self) -> dict[str, Any]:
        """As recorded in bundle.json: what an app must reproduce to feed the bundle."""
        recorded = {
            "id": self.id,
            "kwargs": self.kwargs,
            "observation_labels": list(self.observation_labels),
            "wrappers": [{"name": name, "kwargs": options} for name, options in self.wrappers],
        }
        if self.stack is not None:
            recorded["stack"] = self.stack.to_json()
        if self.preprocess:
            recorded["preprocess"] = steps_to_json(self.preprocess)
        return recorded

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> EnvSpec:
        return cls(
            id=data["id"],
            kwargs=dict(data.get("kwargs") or {}),
            observation_labels=tuple(data.get("observation_labels") or ()),
            wrappers=tuple((w["name"], dict(w.get("kwargs") or {})) for w in data.get("wrappers") or ()),
            preprocess=parse_steps(data.get("preprocess")),
            stack=StackSpec.from_json(data.get("stack")),
        )


@dataclass(frozen=True)
class DataSpec:
    episodes: int | None = 30
    """Whole black-box episodes to collect (None when `steps` is given)."""
    steps: int | None = None
    """Collect this many steps instead of whole episodes."""
    seed: int = 0
    """Episode k is reset with seed `seed + k`, whatever the number of parallel environments."""
    num_envs: int = 16
    """Environments stepped together; one batched black-box call per step (16 reach the env's own speed: benchmarks/)."""
    epsilon: float = 0.0
    """Exploration while collecting (and in DAgger rounds): with this probability a step executes a uniform random action
    (seeded per episode); the label kept for training is always the black box's greedy action."""
    processes: int | None = None
    """Worker processes stepping the environments while collecting, in DAgger rounds and in the evaluation (None:
    every core for pixel observations, one otherwise); the data is the same whatever it is."""
    backend: str = "local"
    """Where the episodes are collected: local (this machine, `processes` workers) or ray (Ray actors, sharded by seed)."""
    ray_address: str | None = None
    """For backend ray: the cluster's address (the CLI's --ray-address; None: a local Ray instance). Not a manifest key."""
    minari: str | None = None
    """An offline Minari dataset (an id in the local Minari root, or a directory) instead of live episodes: the black
    box relabels every state; `episodes` or `steps` then take the first ones (None: all of them)."""


@dataclass(frozen=True)
class StateChoice:
    kind: StateKind
    selector: str | None = None
    """For kind "select": the name of an automatic selector (pwconvert.pipeline.selectors)."""
    index: int | None = None
    file: Path | None = None
    image: Path | None = None
    ideal: tuple[float, ...] | None = None

    def describe(self) -> dict[str, Any]:
        """The choice as written in the manifest, for provenance in the bundle."""
        if self.kind == "select":
            return {"select": self.selector}
        if self.kind == "index":
            return {"index": self.index}
        if self.kind == "ideal":
            return {"ideal": list(self.ideal or ())}
        return {"file": str(self.file)}


@dataclass(frozen=True)
class PrototypeSpec:
    name: str
    weight: float
    """W'[i, j]: how strongly (and with which sign) this prototype's similarity drives its action."""
    state: StateChoice
    sha256: str | None = None
    """The pinned state's sha256 (as bundle.json records it): a re-wrap that lands elsewhere fails unless re-pinned."""


@dataclass(frozen=True)
class ActionSpec:
    name: str
    activation: Activation | None
    """Continuous actions only; None means identity. Discrete scores are softmaxed."""
    prototypes: tuple[PrototypeSpec, ...]


@dataclass(frozen=True)
class TrainingConfig:
    prototype_size: int = 50
    """Width of each projection head's space (the paper's reference code: 50; 16 for CartPole)."""
    epochs: int | None = None
    """A fixed number of epochs (the best one on validation is kept); None: train until validation stops improving."""
    patience: int = 8
    """Without a fixed `epochs`: stop after this many epochs in which the validation loss did not improve by 0.1%."""
    max_steps: int = 20_000
    """Budget of optimizer steps per fit, whatever the stopping rule."""
    polish: int = 30
    """L-BFGS iterations after the epochs, on the training states fitted worst; kept 10 at a time while they lower the
    loss on all training states (0: off)."""
    max_seconds: float | None = None
    """Optional wall-clock budget per fit (a wrap that hits it is no longer reproducible to the byte)."""
    batch_size: int = 256
    lr: float = 0.02
    """Adam learning rate."""
    lr_decay: float = 0.9
    """Exponential learning-rate decay per epoch."""
    eps: float = 1e-5
    """Similarity epsilon: the maximum similarity is log(1/eps)."""
    value_temperature: float = 0.5
    """Value-based agents only: the heads learn softmax(Q / tau), tau this fraction of the median gap between the best
    two action values on the training states, instead of the best action alone (0: the best action alone, the paper's
    loss). Near-tied values then teach a near-even choice rather than a certainty."""
    seed: int = 0
    holdout: float = 0.2
    """Fraction of episodes held out to measure fidelity; never trained on."""
    validation: float = 0.1
    """Fraction of episodes used to stop training and pick the best epoch (0: the training loss decides)."""
    threads: int = 1
    """torch threads while training: the heads are small, and more threads collapse when another process is busy."""
    dagger: int = 6
    """DAgger rounds after the first fit: the wrapper drives, the black box labels what it visits, the heads retrain
    on everything; rounds stop early once on-policy agreement stops improving (see `dagger_patience`; 0: off)."""
    dagger_patience: int = 2
    """DAgger stops after this many rounds in a row whose agreement (the mean over their episodes) did not beat the
    best wrapper's so far by more than one standard error: one round's, from a few episodes, can dip while the next
    round's improves."""
    dagger_episodes: int | None = None
    """Episodes the wrapper drives per DAgger round (None: as many as the data's episodes, at least 4; 10 with steps)."""


@dataclass(frozen=True)
class EvaluationSpec:
    episodes: int = 30
    """Episodes of the exported ONNX policy run after wrapping to measure its reward (0 skips)."""
    seed: int = 1_000_000
    """First evaluation seed; far from the data seeds so the bundle is scored on unseen episodes."""
    epsilon: float = 0.0
    """Exploration in the evaluation episodes: the bundle and the black box execute the same seeded random actions."""
    familiarity_target: float = 0.05
    """Share of in-distribution states the bundle's familiarity threshold may flag unfamiliar (measured on the
    evaluation episodes)."""


@dataclass(frozen=True)
class Manifest:
    path: Path
    name: str
    agent: AgentSpec
    env: EnvSpec
    data: DataSpec
    actions: tuple[ActionSpec, ...]
    training: TrainingConfig
    evaluation: EvaluationSpec

    @property
    def prototypes(self) -> list[tuple[int, PrototypeSpec]]:
        """(action index, prototype) in bundle order: by action, then as listed."""
        return [(i, p) for i, a in enumerate(self.actions) for p in a.prototypes]

    def with_seed(self, seed: int) -> Manifest:
        """The same manifest with data and training seeded by `seed` (the CLI's --seed)."""
        return replace(self, data=replace(self.data, seed=seed), training=replace(self.training, seed=seed))


def default_name(env_id: str) -> str:
    """`CartPole-v1` -> `cartpole`, `ALE/Pong-v5` -> `ale-pong`."""
    base = re.sub(r"-v\d+$", "", env_id)
    return re.sub(r"[^a-z0-9_.]+", "-", base.lower()).strip("-") or "agent"


def load_manifest(path: str | Path) -> Manifest:
    """Read and check a manifest; raise ManifestError naming the file, the field and the fix."""
    path = Path(path)
    if not path.is_file():
        raise ManifestError(f"{path}: manifest file not found. Pass the path of a YAML manifest (see README.md).")
    try:
        text = path.read_text()
        raw = yaml.safe_load(text)
        lines = yaml_lines(yaml.compose(text))
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ManifestError(f"{path}: not valid YAML{where}: {getattr(exc, 'problem', exc)}. Fix the syntax.") from exc
    except UnicodeDecodeError as exc:
        raise ManifestError(f"{path}: not a text file; a manifest is YAML text.") from exc
    except DuplicateKey as exc:
        raise ManifestError(f"{path}: {exc}.") from exc
    except RecursionError as exc:
        raise ManifestError(f"{path}: the YAML nests too deeply to be a manifest. Fix the file.") from exc
    return parse_manifest(raw, path, lines)


class DuplicateKey(ValueError):
    """A mapping in the manifest gives the same key twice."""


def yaml_lines(node: Any, prefix: tuple[Any, ...] = ()) -> dict[tuple[Any, ...], int]:
    """Line number (1-based) of every key and list item in a composed YAML document, by its path."""
    lines: dict[tuple[Any, ...], int] = {}
    if node is None:
        return lines
    lines[prefix] = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        seen: set[Any] = set()
        for key, value in node.value:
            path = (*prefix, key.value if isinstance(key, yaml.ScalarNode) else key.start_mark.line)
            if path[-1] in seen:
                raise DuplicateKey(f"line {key.start_mark.line + 1}: the key '{path[-1]}' appears twice in the same mapping; YAML would silently keep the last. Keep one")
            seen.add(path[-1])
            lines.update(yaml_lines(value, path))
            lines[path] = key.start_mark.line + 1
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            lines.update(yaml_lines(item, (*prefix, i)))
    return lines


def parse_manifest(raw: Any, path: Path, lines: dict[tuple[Any, ...], int] | None = None) -> Manifest:
    """Build a Manifest from already-parsed YAML; `path` locates relative files and names the file in errors.

    `lines` (path in the document -> line) lets each schema error point at its line in the YAML file.
    """
    if not isinstance(raw, dict):
        raise ManifestError(f"{path}: a manifest is a YAML mapping with keys pwconvert, env and actions; found {type(raw).__name__}.")
    problems = schema_problems(raw, "manifest")
    if problems:
        located = [_at_line(where, text, lines or {}) for where, text in problems]
        raise ManifestError(f"{path}: the manifest does not match schemas/manifest.schema.json: " + "; ".join(located) + ".")
    base = path.parent
    env = EnvSpec.from_json(raw["env"])
    data_raw = raw.get("data") or {}
    steps = data_raw.get("steps")
    minari = data_raw.get("minari")
    if minari and data_raw.get("backend", "local") != "local":
        raise ManifestError(f"{path}: data.minari reads a stored dataset in this process, so data.backend: {data_raw['backend']} does not apply; remove one of the two.")
    data = DataSpec(
        episodes=None if steps is not None else data_raw.get("episodes", None if minari else DataSpec.episodes),
        steps=steps,
        seed=data_raw.get("seed", DataSpec.seed),
        num_envs=data_raw.get("num_envs", DataSpec.num_envs),
        epsilon=float(data_raw.get("epsilon", DataSpec.epsilon)),
        processes=data_raw.get("processes"),
        backend=data_raw.get("backend", DataSpec.backend),
        minari=minari,
    )
    actions = tuple(_parse_action(a, base) for a in raw["actions"])
    names = [p.name for a in actions for p in a.prototypes]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ManifestError(f"{path}: prototype names must be unique, but {', '.join(map(repr, duplicates))} appear more than once; rename them.")
    return Manifest(
        path=path,
        name=raw.get("name") or default_name(env.id),
        agent=AgentSpec(**(raw.get("agent") or {}), base_dir=base),
        env=env,
        data=data,
        actions=actions,
        training=TrainingConfig(**(raw.get("training") or {})),
        evaluation=EvaluationSpec(**(raw.get("evaluation") or {})),
    )


def _at_line(where: tuple[Any, ...], text: str, lines: dict[tuple[Any, ...], int]) -> str:
    """`text` prefixed with the YAML line of `where` (or of its nearest enclosing entry)."""
    for depth in range(len(where), -1, -1):
        if where[:depth] in lines:
            return f"line {lines[where[:depth]]}: {text}"
    return text


def _parse_action(raw: dict[str, Any], base: Path) -> ActionSpec:
    return ActionSpec(
        name=raw["name"],
        activation=raw.get("activation"),
        prototypes=tuple(
            PrototypeSpec(name=p["name"], weight=float(p["weight"]), state=_parse_state(p["state"], base), sha256=p.get("sha256"))
            for p in raw["prototypes"]
        ),
    )


def _parse_state(raw: dict[str, Any], base: Path) -> StateChoice:
    if "select" in raw:
        return StateChoice(kind="select", selector=raw["select"])
    if "index" in raw:
        return StateChoice(kind="index", index=raw["index"])
    if "ideal" in raw:
        return StateChoice(kind="ideal", ideal=tuple(float(v) for v in raw["ideal"]))
    image = base / raw["image"] if raw.get("image") else None
    return StateChoice(kind="file", file=base / raw["file"], image=image)
