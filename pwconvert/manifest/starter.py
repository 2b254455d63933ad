"""`pwconvert init`: a starter manifest that `wrap` accepts as it is, for a person to rename and refine.

Discrete actions get `confident` prototypes (typical, sure, distinct states: what people read best): one each, or
VALUE_BASED_PROTOTYPES each for a value-based agent, whose near-tied action values one prototype per action fits on
only part of its own states (benchmarks/bench_dagger.py, case dqn-4); with `--propose`, an action the black box rarely
or never takes gets no more of them than it has candidates that show it chosen (one where none does). Each continuous
action dimension gets a +1 and a -1 prototype chosen with `ideal` (the states where the black box pushes that
dimension to its upper and to its lower bound), with the matching signs in W'. Action and feature names come from the
environment where it has them (`get_action_meanings()`, as Atari offers), else from a table of common environments,
else "action i".
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from pwconvert.agents import load_or_suggest
from pwconvert.errors import ManifestError
from pwconvert.manifest import AgentSpec, EnvSpec, default_name, parse_manifest
from pwconvert.pipeline.envs import make_env, spaces_of

KNOWN = {
    "CartPole": (["push left", "push right"], ["cart position", "cart velocity", "pole angle", "pole angular velocity"]),
    "LunarLander": (["do nothing", "fire left engine", "fire main engine", "fire right engine"],
                    ["x", "y", "x velocity", "y velocity", "angle", "angular velocity", "left leg down", "right leg down"]),
    "LunarLanderContinuous": (["main engine", "side engines"],
                              ["x", "y", "x velocity", "y velocity", "angle", "angular velocity", "left leg down", "right leg down"]),
    "Acrobot": (["torque -1", "no torque", "torque +1"], ["cos joint 1", "sin joint 1", "cos joint 2", "sin joint 2", "joint 1 velocity", "joint 2 velocity"]),
    "MountainCar": (["push left", "no push", "push right"], ["position", "velocity"]),
    "MountainCarContinuous": (["force"], ["position", "velocity"]),
    "Pendulum": (["torque"], ["cos angle", "sin angle", "angular velocity"]),
    "BipedalWalker": (["hip 1", "knee 1", "hip 2", "knee 2"], []),
    "CarRacing": (["steering", "gas", "brake"], []),
}
VALUE_BASED_PROTOTYPES = 4
"""Prototypes per action that init writes for an agent whose outputs are action values."""


def _names(env: object, env_id: str, count: int, features: int) -> tuple[list[str], list[str]]:
    family = env_id.split("/")[-1].rsplit("-v", 1)[0]
    actions, labels = KNOWN.get(family, ([], []))
    meanings = getattr(getattr(env, "unwrapped", env), "get_action_meanings", None)
    if callable(meanings):
        actions = [m.lower().replace("_", " ") for m in meanings()]
    actions = actions if len(actions) == count else [f"action {i}" for i in range(count)]
    labels = labels if len(labels) == features else []
    return actions, labels


def _proposed(parsed, black_box, count: int, sheet: Path, entries: list[dict]) -> str:
    """Pin each action's best candidates as its prototypes, in order; the header lines listing every candidate to swap in."""
    from pwconvert.manifest.propose import candidate_sheet, propose

    proposal = propose(parsed, black_box, count)
    candidate_sheet(parsed, proposal).save(sheet)
    lines = [f"# Candidate prototypes, drawn in {sheet} with their scores: an action's prototypes below are its first\n"
             "# candidates (#1, #2, ...); to use another, copy its state and sha256 over (the sha256 pins the state: a wrap on\n"
             "# other data fails instead of quietly showing another state under your name).\n"]
    for entry, per in zip(entries, proposal.candidates):
        lines.append(f"#   {entry['name']}:\n")
        shown = [c for c in per if c.shown]  # a prefix: confident falls back only once the action's own states are used up
        keep = max(1, len(shown)) if len(shown) < len(per) else len(entry["prototypes"])  # no more prototypes than states that show it
        if not shown or keep < len(entry["prototypes"]):
            entry["prototypes"] = entry["prototypes"][:keep]
            lines.append(f"#     (written with {keep} prototype{'s' if keep > 1 else ''}: "
                         + (f"only {len(shown)} of its candidates show the black box choosing it)\n" if shown else "the black box never chose it)\n"))
        for prototype, candidate in zip(entry["prototypes"], per):
            prototype.update(state={"index": candidate.row}, sha256=candidate.sha256)
        lines += [f"#     #{k + 1} state: {c.state()}, sha256: {c.sha256}\n#        {c.summary()}\n" for k, c in enumerate(per)]
    return "".join(lines)


def _shown(latent: str | dict | None) -> str:
    """'features', or element N of the forward's tuple output, for the starter's header."""
    return f"element {latent['output']} of the forward's output" if isinstance(latent, dict) else f"'{latent}'"


def _unique(names: list[str]) -> list[str]:
    """Append a counter to repeated names (Atari has duplicate meanings in some games)."""
    seen: dict[str, int] = {}
    out = []
    for name in names:
        seen[name] = seen.get(name, 0) + 1
        out.append(name if seen[name] == 1 else f"{name} {seen[name]}")
    return out


def starter_manifest(
    agent: Path, env_id: str, trust: bool = False, kwargs: dict | None = None, factory: str | None = None, factory_kwargs: dict | None = None,
    base_dir: Path | None = None, output: int | None = None, propose: int = 0, sheet: Path | None = None, vecnormalize: Path | None = None,
    q_values: bool | None = None,
) -> str:
    """The YAML text of a manifest for `agent` in `env_id`, checked against the schema and the agent.

    A state dict needs `factory` ('package.module:function', looked up in `base_dir`, else the current directory,
    where the manifest should then be written) and, if it takes any, `factory_kwargs`. `q_values` says the agent's
    outputs are action values (written as agent.q_values; SB3 DQN and QR-DQN zips say so themselves). With `propose` K, the data is
    collected and K pinned candidates per action are drawn into `sheet` (manifest.propose) and listed in the header.
    """
    env_spec = EnvSpec(env_id, kwargs or {})
    env = make_env(env_spec)
    observation, space = spaces_of(env, env_spec)
    spec = AgentSpec(factory=factory, factory_kwargs=factory_kwargs or None, base_dir=base_dir or Path.cwd(), output=output, q_values=q_values)
    black_box, suggested = load_or_suggest(agent, spec, observation, trust, vecnormalize=vecnormalize)
    actions, labels = _names(env, env_id, space.size, int(np.prod(observation.shape)) if len(observation.shape) == 1 else -1)
    env.close()
    entries = []
    per_action = VALUE_BASED_PROTOTYPES if space.discrete and black_box.q_values else 1
    if space.discrete:
        for name in _unique(actions):
            names = _unique([f"typical '{name}' state"] * per_action)
            entries.append({"name": name, "prototypes": [{"name": n, "weight": 1.0, "state": {"select": "confident"}} for n in names]})
    else:
        squashed = black_box.squash == "tanh" or (np.all(space.low == -1) and np.all(space.high == 1))
        rest = np.clip(np.zeros(space.size), space.low, space.high)  # the other dimensions stay neutral
        for i, name in enumerate(_unique(actions)):
            high, low = rest.copy(), rest.copy()
            high[i] = space.high[i] if np.isfinite(space.high[i]) else 1.0
            low[i] = space.low[i] if np.isfinite(space.low[i]) else -1.0
            entries.append({
                "name": name,
                "activation": "tanh" if squashed else "identity",
                "prototypes": [
                    {"name": f"{name} high", "weight": 1.0, "state": {"ideal": [float(v) for v in high]}},
                    {"name": f"{name} low", "weight": -1.0, "state": {"ideal": [float(v) for v in low]}},
                ],
            })
    manifest = {
        "pwconvert": 1,
        "name": default_name(env_id),
        "agent": {
            "format": black_box.format, **({"head": black_box.head.name} if black_box.head is not None else {"latent": suggested or black_box.split.latent}),
            **({"output": output} if output is not None else {}), **({"q_values": q_values} if q_values is not None else {}),
            **({"factory": factory} if factory else {}), **({"factory_kwargs": factory_kwargs} if factory_kwargs else {}),
        },
        "env": {"id": env_id, **({"kwargs": kwargs} if kwargs else {}), **({"observation_labels": labels} if labels else {})},
        "data": {"episodes": 30, "seed": 0},
        "actions": entries,
    }
    parsed = parse_manifest(manifest, Path("manifest.yaml"))  # what init writes, wrap must accept
    proposed = ""
    if propose:
        if not space.discrete:
            raise ManifestError(f"init --propose: {env_id} has continuous actions; candidates are proposed for discrete actions only (the starter's +1/-1 `ideal` prototypes apply). Leave out --propose.")
        proposed = _proposed(parsed, black_box, propose, sheet or Path("candidates.png"), entries)
    header = (
        f"# Starter pwconvert manifest for {agent.name} on {env_id}, written by `pwconvert init`.\n"
        + (f"# The agent's output is not one final linear layer: z is taken from {_shown(suggested)}, what every path to\n"
           "# its output passes through (`pwconvert inspect` lists the other candidates for agent.latent).\n" if suggested else "")
        + ("# The agent has BatchNorm layers: set agent.batchnorm to running (eval mode) or per_state (each state normalised\n"
           "# by its own statistics, as a module left in train mode at batch size 1); `pwconvert inspect --env` compares them.\n"
           if black_box.other_batchnorm is not None else "")
        + (f"# The agent's outputs are action values, often near-tied: each action gets {VALUE_BASED_PROTOTYPES} prototypes, so that the wrapper\n"
           "# can follow its choices closely. `confident` may pick look-alike states for one action; `init --propose "
           f"{VALUE_BASED_PROTOTYPES}`\n# pins distinct ones.\n" if per_action > 1 else "")
        + "# Rename the actions and prototypes to what the prototype pictures show (wrap writes them into the bundle),\n"
        "# and choose prototype states deliberately: {index: N}, {file: state.npy}, {ideal: [...]}, {select: confident}\n"
        "# (the default: typical, sure and distinct states), {select: class_mean} (the paper's choice).\n"
        + proposed
    )
    return header + yaml.safe_dump(manifest, sort_keys=False, allow_unicode=True, width=120)
