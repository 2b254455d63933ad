"""What a wrap records: bundle.json, the weights file and the test vectors, built from the finished stages.

`wrap` runs the stages and gathers what they produce in a `WrapRun`; everything written into the bundle is derived
from it here, so the pipeline reads as its stages and the bundle's contents read as one place.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from typing import Any

import numpy as np
import torch

from pwconvert import BUNDLE_FORMAT_VERSION, __version__
from pwconvert.agents import BlackBox
from pwconvert.agents.torch_onnx import OPSET
from pwconvert.manifest import Manifest
from pwconvert.pipeline.actions import ActionMap
from pwconvert.pipeline.collect import Trajectories
from pwconvert.pipeline.dagger import DaggerResult
from pwconvert.pipeline.export import EXPORT_ATOL, EXPORT_RTOL, ExportCheck, LatentProbe, torch_outputs
from pwconvert.pipeline.model import ExportedPolicy
from pwconvert.pipeline.package import slug
from pwconvert.pipeline.select import PrototypeChoice, state_sha256
from pwconvert.pipeline.train import Splits, TrainResult
from pwconvert.runtime.contract import input_contract
from pwconvert.runtime.integrity import MODEL
from pwconvert.spaces import ActionSpace, ObservationSpace

TEST_VECTOR_STATES = 64


@dataclass
class WrapRun:
    """What the stages have produced so far; the bundle is built from it."""

    manifest: Manifest
    observation: ObservationSpace
    actions: ActionMap
    black_box: BlackBox
    split_diff: float
    data: Trajectories
    splits: Splits
    prototypes: list[PrototypeChoice]
    weights: np.ndarray  # W' (M, P)
    first: TrainResult
    """The first fit, on the black box's own episodes."""
    rounds: DaggerResult
    trained: TrainResult
    """The wrapper kept: the most faithful on its own trajectories."""
    policy: ExportedPolicy
    probe: LatentProbe
    export_check: ExportCheck
    evaluation: dict[str, Any] | None
    session_options: dict[str, Any]
    latencies: dict[str, float]
    multiply_adds: int | None
    familiarity: dict[str, Any]
    requires: dict[str, Any]
    """The oldest ONNX runtime the graph needs (runtime.contract.runtime_requirements)."""
    warnings: list[str] = field(default_factory=list)
    """What the wrap warned about the data and the pins (pipeline.diagnostics, pipeline.select)."""
    clarity: list[dict[str, Any]] = field(default_factory=list)
    """Per prototype: the black box's confidence percentile there and its warnings (diagnostics.prototype_clarity)."""


def graph_metadata(manifest: Manifest, prototypes: list[PrototypeChoice], action_space: ActionSpace, obs_shape: tuple[int, ...]) -> dict[str, Any]:
    return {
        "env_id": manifest.env.id,
        "observation_shape": list(obs_shape),
        "action_space": action_space.to_json(),
        "action_names": [a.name for a in manifest.actions],
        "prototype_names": [p.spec.name for p in prototypes],
        "prototype_actions": [p.action for p in prototypes],
        "prototype_weights": [p.spec.weight for p in prototypes],
        "similarity_eps": repr(manifest.training.eps),
    }


def weight_tensors(run: WrapRun) -> dict[str, np.ndarray]:
    """Head weights, cached latent prototypes and W', re-loadable for fine-tuning."""
    model = run.trained.model
    tensors = {f"heads.{k}": v.detach().numpy() for k, v in model.heads.state_dict().items()}
    tensors["prototypes"] = model.cached_prototypes.numpy()  # (P, D) p_ij
    tensors["prototype_latents"] = model.prototype_latents.numpy()  # (P, L) f_enc(s_p)
    tensors["weights"] = run.weights  # (M, P) W'
    return tensors


def test_vectors(run: WrapRun) -> dict[str, np.ndarray]:
    """Held-out states and the prototype states, with the torch wrapper's outputs on them."""
    test = run.splits.test
    picks = test[np.linspace(0, len(test) - 1, min(TEST_VECTOR_STATES, len(test))).astype(int)]
    obs = np.concatenate([run.data.obs[picks], np.stack([p.state for p in run.prototypes]).astype(run.data.obs.dtype)])
    z, _ = run.probe.run(obs)
    return {
        "obs": obs, "latents": z, **torch_outputs(run.policy, z), "prototype_rows": np.arange(len(picks), len(obs)),
        "prototypes": run.trained.model.cached_prototypes.numpy(),  # for the float32-aware tolerance of validate
    }


def bundle_meta(run: WrapRun) -> dict[str, Any]:
    """bundle.json, without the file hashes (the bundle writer adds them)."""
    manifest, data, action_space, black_box = run.manifest, run.data, run.actions.space, run.black_box
    actions = []
    for i, spec in enumerate(manifest.actions):
        entry: dict[str, Any] = {"name": spec.name}
        if action_space.discrete:
            entry.update(activation="softmax", value=i + action_space.start)
        else:
            bounds = action_space.to_json()
            entry.update(activation=spec.activation or "identity", low=bounds["low"][i], high=bounds["high"][i])
        actions.append(entry)
    protos = []
    for j, proto in enumerate(run.prototypes):
        stem = f"prototypes/{j:02d}-{slug(proto.spec.name)}"
        row = proto.row
        protos.append({
            "name": proto.spec.name,
            "action": proto.action,
            "weight": proto.spec.weight,
            "image": f"{stem}.png",
            "state": f"{stem}.npy",
            "selection": proto.spec.state.describe(),
            "dataset_index": row,
            "episode": None if row is None else int(data.episode[row]),
            "step": None if row is None else int(data.step[row]),
            "sha256": state_sha256(proto.state),
            **run.clarity[j],  # confidence_percentile, warnings
        })
    eps = manifest.training.eps
    return {
        "pwconvert_bundle": BUNDLE_FORMAT_VERSION,
        "pwconvert_version": __version__,
        "name": manifest.name,
        "run": {  # what differs between two wraps of the same inputs; bundle.json's integrity hashes it apart
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "training_seconds": round(run.first.seconds, 3),
            "dagger_training_seconds": round(sum(r.get("train_seconds", 0.0) for r in run.rounds.rounds), 3),
            "batch_1_latency_us": run.latencies,
        },
        "source_agent": {
            "file": black_box.path.name,
            "format": black_box.format,
            "sha256": black_box.sha256,
            "head": black_box.head.name if black_box.head is not None else None,
            "q_values": black_box.q_values,
            "latent": black_box.split.latent,
            "latent_size": black_box.latent_size,
            "split_check_max_abs_diff": run.split_diff,
            "details": black_box.details,
            "spec": manifest.agent.to_json(),
            "factory": black_box.factory,
            "batchnorm": black_box.batchnorm_check,
        },
        "env": manifest.env.to_json(),
        "observation_space": run.observation.to_json(),
        "action_space": action_space.to_json(),
        "action_map": run.actions.describe(),
        "actions": actions,
        "prototypes": protos,
        "model": {
            "file": MODEL,
            "opset": OPSET,
            "requires": run.requires,
            "input": input_contract(run.observation),
            "outputs": {
                "action": {"dtype": "int64" if action_space.discrete else "float32", "shape": ["batch"] if action_space.discrete else ["batch", action_space.size]},
                "action_values": {"dtype": "float32", "shape": ["batch", action_space.size]},
                "similarities": {"dtype": "float32", "shape": ["batch", len(run.prototypes)]},
                "contributions": {"dtype": "float32", "shape": ["batch", len(run.prototypes)]},
                "familiarity": {"dtype": "float32", "shape": ["batch"]},
            },
            "similarity_eps": eps,
            "max_similarity": math.log(1.0 / eps),
            "multiply_adds": run.multiply_adds,
        },
        "runtime": run.session_options,
        "familiarity": run.familiarity,
        "training": {
            **asdict(manifest.training), "best_epoch": run.first.best_epoch, "epochs_run": len(run.first.history), "steps": run.first.steps,
            "stopped": run.first.stopped, "value_targets_temperature": run.first.temperature, "polished": run.first.polish,
            "torch": torch.__version__,
        },
        "data": {
            "episodes": int(len(data.episode_seeds)),
            "states": len(data),
            "seed": manifest.data.seed,
            "num_envs": manifest.data.num_envs,
            "epsilon": manifest.data.epsilon,
            "source": {"minari": manifest.data.minari} if manifest.data.minari else {"backend": manifest.data.backend},
            "explored_share": float(data.explored.mean()) if data.explored is not None else 0.0,
            "distinct_episodes": data.distinct_episodes(),
            "warnings": list(run.warnings),
            "split": {"unit": run.splits.unit, "train": len(run.splits.train), "val": len(run.splits.val), "test": len(run.splits.test)},
            "black_box_return": data.return_stats(),
        },
        "metrics": {
            "fidelity": {"metric": run.trained.metric, **run.trained.fidelity, **_on_policy_headline(run.evaluation)},
            "dagger": {"kept_round": run.rounds.kept, "rounds": [{k: v for k, v in r.items() if k != "train_seconds"} for r in run.rounds.rounds]},
            "export": {
                "max_abs_diff": run.export_check.max_abs_diff,
                "tolerance_used": run.export_check.tolerance_used,
                "states": run.export_check.states,
                "rtol": EXPORT_RTOL,
                "atol": EXPORT_ATOL,
            },
            "evaluation": run.evaluation,
        },
    }


def _on_policy_headline(evaluation: dict[str, Any] | None) -> dict[str, Any]:
    """The fidelity that matters, on the bundle's own trajectories, beside the held-out and training figures."""
    if not evaluation:
        return {}
    score = evaluation["on_policy"]
    headline = {"on_policy": score["value"], "on_policy_states": score["states"]}
    if "near_tie" in score:
        headline["on_policy_near_tie"] = score["near_tie"]
    return headline
