"""Agents that are not examples, trained here and wrapped as a new user would: SB3 DQN and A2C, sb3-contrib QR-DQN and
ARS (its linear policy: z is the observation itself), and a dueling TorchScript Q-net on CartPole-v1; an SB3 DQN and
PPO on Acrobot-v1, an environment no example uses; an sb3-contrib TQC (continuous torque) on Pendulum-v1.

    python benchmarks/bench_unseen.py [AGENT ...]   # default: every agent; 5-10 minutes each on 2 cores

Each SB3 agent is trained with the RL Baselines3 Zoo's settings for its algorithm and environment (the Acrobot PPO
without the zoo's VecNormalize, and for 300,000 of its 1,000,000 steps; the ARS with sb3-contrib's defaults but
n_delta 2; the best greedy checkpoint kept, looked at
every 5,000 steps). `dueling` is the trained DQN's Q-function rebuilt as a dueling net,
q = V(f) + A(f) - mean A(f), and saved as TorchScript: its output is no single linear layer, so `init` must find
`agent.latent` itself. Then `pwconvert init` writes the manifest and `pwconvert wrap` runs with every default, and
again (discrete actions) with one prototype per action, chosen as the paper does (`class_mean`): fidelity with each, and the black box's
confidence at each prototype as bundle.json records it, with wrap's warnings. init gives a value-based agent several
`confident` prototypes per action, so for those a third wrap keeps only init's first one per action: what the others
buy. The agents measured replace their entries in unseen.json; UNSEEN.md is rewritten from it.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import dagger_path, machine, split_text, write_results  # noqa: E402

CHECK_EVERY = 5000
OFF_POLICY = {"learning_rate": 2.3e-3, "batch_size": 64, "buffer_size": 100_000, "learning_starts": 1000, "gamma": 0.99,
              "target_update_interval": 10, "train_freq": 256, "gradient_steps": 128, "exploration_fraction": 0.16,
              "exploration_final_eps": 0.04}
AGENTS = {
    # name: (package, algorithm, constructor options, environments, training steps, environment id)
    "dqn": ("stable_baselines3", "DQN", {**OFF_POLICY, "policy_kwargs": {"net_arch": [256, 256]}}, 1, 80_000, "CartPole-v1"),
    "a2c": ("stable_baselines3", "A2C", {"ent_coef": 0.0}, 8, 500_000, "CartPole-v1"),
    "qrdqn": ("sb3_contrib", "QRDQN", {**OFF_POLICY, "policy_kwargs": {"net_arch": [256, 256], "n_quantiles": 10}}, 1, 80_000, "CartPole-v1"),
    "acrobot-dqn": ("stable_baselines3", "DQN", {"learning_rate": 6.3e-4, "batch_size": 128, "buffer_size": 50_000, "learning_starts": 0, "gamma": 0.99,
                    "target_update_interval": 250, "train_freq": 4, "gradient_steps": -1, "exploration_fraction": 0.12,
                    "exploration_final_eps": 0.1, "policy_kwargs": {"net_arch": [256, 256]}}, 1, 100_000, "Acrobot-v1"),
    "acrobot-ppo": ("stable_baselines3", "PPO", {"n_steps": 256, "gae_lambda": 0.94, "gamma": 0.99, "n_epochs": 4, "ent_coef": 0.0}, 16, 300_000, "Acrobot-v1"),
    "ars": ("sb3_contrib", "ARS", {"n_delta": 2}, 1, 50_000, "CartPole-v1"),
    "tqc": ("sb3_contrib", "TQC", {"learning_rate": 1e-3}, 1, 20_000, "Pendulum-v1"),
}
POLICIES = {"ars": "LinearPolicy"}
"""The policy class where it is not MlpPolicy."""
DERIVED = {"dueling": "dqn"}
"""Agents rebuilt from a trained one (same function, another architecture and format)."""
Q_NETWORKS = {"dueling"}
"""Given to init with --q-values, as README tells the user of a custom Q-network (SB3 zips say it themselves)."""


def env_id(name: str) -> str:
    return AGENTS[DERIVED.get(name, name)][5]


def continuous(name: str) -> bool:
    import gymnasium as gym

    return isinstance(gym.make(env_id(name)).action_space, gym.spaces.Box)


def greedy(model, env_name: str) -> float:
    """Mean return of `model.predict(deterministic=True)` over 10 seeded episodes of `env_name`."""
    import gymnasium as gym

    env, returns = gym.make(env_name), []
    for k in range(10):
        obs, _ = env.reset(seed=100 + k)
        done, total = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action if isinstance(env.action_space, gym.spaces.Box) else int(action))
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


def train(name: str, out: Path) -> float:
    """Train agent `name` and save its best greedy checkpoint to `out`; that checkpoint's greedy return."""
    import importlib

    import torch
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env

    torch.set_num_threads(1)
    package, algorithm, options, envs, steps, env_name = AGENTS[name]
    out.parent.mkdir(parents=True, exist_ok=True)

    class KeepBest(BaseCallback):
        best, due = -np.inf, CHECK_EVERY

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.due:
                self.due += CHECK_EVERY
                score = greedy(self.model, env_name)
                if score > self.best:
                    self.best = score
                    self.model.save(out)
            return True

    cls = getattr(importlib.import_module(package), algorithm)
    model = cls(POLICIES.get(name, "MlpPolicy"), make_vec_env(env_name, n_envs=envs, seed=0), seed=0, verbose=0, **options)
    keeper = KeepBest()
    model.learn(steps, callback=keeper)
    return keeper.best


def dueling(zip_path: Path, out: Path, env_name: str) -> float:
    """The DQN zip's Q-network as a TorchScript dueling net with the same outputs; its greedy return."""
    import torch
    from stable_baselines3 import DQN
    from torch import nn

    q_net = DQN.load(zip_path, device="cpu").q_net.q_net  # Linear, ReLU, Linear, ReLU, Linear

    class Dueling(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            last = q_net[-1]
            self.features = nn.Sequential(*list(q_net)[:-1])
            self.advantage = nn.Linear(last.in_features, last.out_features)
            self.value = nn.Linear(last.in_features, 1)
            with torch.no_grad():
                self.advantage.load_state_dict(last.state_dict())
                self.value.weight.copy_(last.weight.mean(dim=0, keepdim=True))  # V(f) = mean A(f): q = A(f) exactly
                self.value.bias.copy_(last.bias.mean().reshape(1))

        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            f = self.features(obs)
            a = self.advantage(f)
            return self.value(f) + a - a.mean(dim=1, keepdim=True)

    torch.jit.script(Dueling().eval()).save(str(out))

    class Greedy:
        def __init__(self, module) -> None:
            self.module = module

        def predict(self, obs, deterministic: bool = True):
            with torch.no_grad():
                return int(self.module(torch.as_tensor(obs, dtype=torch.float32)[None]).argmax()), None

    return greedy(Greedy(torch.jit.load(str(out))), env_name)


def agent_file(name: str, folder: Path, trained: dict[str, tuple[Path, float]]) -> tuple[Path, float]:
    """(checkpoint, greedy return) of agent `name`, trained (or rebuilt) once per run."""
    if name not in trained:
        if name in DERIVED:
            source, _ = agent_file(DERIVED[name], folder, trained)
            path = folder / f"{name}.pt"
            trained[name] = (path, dueling(source, path, env_id(name)))
        else:
            path = folder / f"{name}.zip"
            trained[name] = (path, train(name, path))
    return trained[name]


def first_only(manifest: dict, selector: str | None = None) -> dict:
    """A copy of `manifest` with each action's first prototype only, chosen by `selector` if given."""
    out = copy.deepcopy(manifest)
    for action in out["actions"]:
        action["prototypes"] = action["prototypes"][:1]
        if selector is not None:
            action["prototypes"][0]["state"] = {"select": selector}
    return out


def describe(name: str) -> tuple[str, int]:
    """(what the agent is, its training steps)."""
    if name in DERIVED:
        return f"{DERIVED[name]}'s Q-function as a dueling TorchScript net", describe(DERIVED[name])[1]
    package, algorithm, _, _, steps, _ = AGENTS[name]
    return f"{package}.{algorithm}" + (f" ({POLICIES[name]})" if name in POLICIES else ""), steps


def measure(name: str, folder: Path, trained: dict[str, tuple[Path, float]]) -> dict:
    import yaml

    from pwconvert.manifest.starter import starter_manifest
    from pwconvert.pipeline.wrap import wrap

    what, steps = describe(name)
    result: dict = {"measured": datetime.now(timezone.utc).isoformat(timespec="seconds"), "machine": machine(), "algorithm": what, "env": env_id(name),
                    "training_steps": steps, "wraps": {}}
    agent, result["agent_greedy_return"] = agent_file(name, folder, trained)
    work = folder / name
    work.mkdir()
    starter = yaml.safe_load(starter_manifest(agent, env_id(name), q_values=True if name in Q_NETWORKS else None))
    per_action = len(starter["actions"][0]["prototypes"])
    manifests = {f"init's manifest ({per_action} prototype{'s' if per_action > 1 else ''} per action)": starter}
    discrete = not continuous(name)
    if discrete:  # init's continuous prototypes are ideal actions, one per extreme: no class to average
        manifests["1 prototype per action, select: class_mean"] = first_only(starter, "class_mean")
        if per_action > 1:
            manifests["init's first prototype per action only"] = first_only(starter)
    for label, manifest in manifests.items():
        path = work / "manifest.yaml"
        path.write_text(yaml.safe_dump(manifest, sort_keys=False))
        result["wraps"][label] = {"agent_keys": manifest.get("agent", {})}
        wrapped = wrap(agent, path, work / "out", force=True)
        meta = json.loads((wrapped.bundle / "bundle.json").read_text())
        result["wraps"][label] |= {
            "fidelity": meta["metrics"]["fidelity"], "evaluation": meta["metrics"]["evaluation"], "dagger": meta["metrics"]["dagger"],
            "seconds": sum(wrapped.timings.values()), "training": {k: meta["training"][k] for k in ("epochs_run", "stopped", "prototype_size")},
            "prototypes": [{k: p[k] for k in ("name", "selection", "episode", "step", "confidence_percentile", "warnings")} for p in meta["prototypes"]],
            "reward_attribution": _attribution(wrapped.bundle, agent, discrete),
        }
    return result


def _attribution(bundle: Path, agent: Path, discrete: bool) -> dict:
    """wrap's own evaluation episodes again (evaluate's defaults), the reward difference split at each episode's
    first different action; continuous actions have none, so they get the reason instead."""
    from pwconvert.pipeline.evaluate import evaluate_bundle

    if not discrete:
        return {"unavailable": "continuous actions have no first different action"}
    return evaluate_bundle(bundle, agent, record=False, attribute=True)["reward_attribution"]


def report(r: dict) -> str:
    lines = [
        "# Agents that are not examples: trained here, wrapped with every default",
        "",
        "Rerun with `python benchmarks/bench_unseen.py [AGENT ...]`. Each agent (the RL Baselines3 Zoo's settings for its "
        "algorithm; the ARS sb3-contrib's defaults with n_delta 2; best greedy checkpoint over 10 episodes kept) is wrapped from `pwconvert init`'s manifest (`confident` "
        "prototypes, several per action for value-based agents; for continuous actions, init's two ideal actions at the extremes), "
        "again with one `class_mean` prototype per action (the paper's choice; discrete actions), "
        "and each value-based agent also with init's first prototype per action only. "
        "Confidence percentile: the share of visited states where the black box chose the prototype's action whose "
        "confidence (probability; value margin for value-based agents) is at or below the prototype's. Warnings: the "
        "distinct texts wrap printed about prototypes (near-identical states, neighbouring steps, an unsure or "
        "disagreeing black box). Near-tie: the share of visited states where the black box values the "
        "wrapper's action within 1% of its best (value-based agents only). DAgger rounds: each round's on-policy figure as "
        "DAgger compared them, the mean over the round's episodes, or, marked \"(pooled)\", over its states for agents measured "
        "before DAgger compared by the mean. The dueling net is the DQN's function: it tests "
        "the format and `agent.latent`, not another agent's behaviour. Reward difference split (`pwconvert evaluate --attribute` on wrap's "
        "30 evaluation episodes): the wrapper's return minus the black box's, paired by seed, as the sum of what the black box itself returns "
        "after replaying the wrapper's episode through its first action that is not the black box's (\"first different action\") and what "
        "the wrapper's play after that adds (\"later play\"); means with standard errors; not measured for agents measured before it existed.",
        "",
        "| agent (measured) | manifest | on-policy accuracy (MSE: continuous actions) | within 1% of best value | held-out / training accuracy or MSE | reward (black box, same seeds) | reward difference, split | least confidence percentile at a prototype | wrap's prototype warnings | DAgger rounds | wrap time |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, a in r["agents"].items():
        for label, w in a["wraps"].items():
            fid, ev = w["fidelity"], w["evaluation"]
            shown = lambda value: f"MSE {value:.2g}" if fid["metric"] == "mse" else f"{100 * value:.2f}%"  # noqa: E731
            rounds = dagger_path(w["dagger"]["rounds"], shown)
            percentiles = [p["confidence_percentile"] for p in w["prototypes"] if p["confidence_percentile"] is not None]
            tie = f"{100 * fid['on_policy_near_tie']:.2f}%" if "on_policy_near_tie" in fid else "-"
            lines.append(
                f"| {name}: {a['algorithm']} on {a['env']}, {a['training_steps']} steps, greedy {a['agent_greedy_return']:.1f} ({a['measured'][:10]}, {a['machine']['cpu']}) | "
                f"{label}{''.join(f'; agent.{k}: {json.dumps(v)}' for k, v in w['agent_keys'].items())} | "
                f"{shown(fid['on_policy'])} ({ev['on_policy']['states']} states) | {tie} | {shown(fid['test'])} / {shown(fid['train'])} | "
                f"{ev['pwnet']['mean']:.1f} ± {ev['pwnet']['se']:.1f} ({ev['black_box']['mean']:.1f} ± {ev['black_box']['se']:.1f}) | "
                f"{split_text(w.get('reward_attribution'))} | "
                f"{f'{100 * min(percentiles):.1f}%' if percentiles else '- (ideal actions)'} | {len({t for p in w['prototypes'] for t in p['warnings']})} | "
                f"{rounds} (kept {w['dagger']['kept_round']}) | {w['seconds']:.0f} s |"
            )
    return "\n".join([*lines, ""])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    names = [*AGENTS, *DERIVED]
    parser.add_argument("agents", nargs="*", help=f"any of {', '.join(names)} (default: every one)")
    args = parser.parse_args()
    unknown = set(args.agents) - set(names)
    if unknown:
        parser.error(f"unknown agents {sorted(unknown)}; choose from {names}")
    args.agents = args.agents or names
    path = HERE / "unseen.json"
    results = json.loads(path.read_text()) if path.exists() else {"agents": {}}
    trained: dict[str, tuple[Path, float]] = {}
    with tempfile.TemporaryDirectory() as folder:
        for name in args.agents:
            print(f"{name} ...", flush=True)
            results["agents"][name] = measure(name, Path(folder), trained)
    results["agents"] = {name: results["agents"][name] for name in names if name in results["agents"]}
    write_results(path, results, report)
    print(report(results))


if __name__ == "__main__":
    main()
