"""Damaged checkpoints, mismatched agents and environments, and checkpoints carrying code.

Every case runs `pwconvert wrap` and must end with a one-paragraph error and exit code 2 (never a traceback,
never a bundle); a checkpoint carrying a payload must never run it unless --trust-checkpoint is given.
"""

from __future__ import annotations

import os
import pickle
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import tally
import torch
from conftest import EXAMPLE, EXAMPLE_AGENT, quick_manifest
from torch import nn
from typer.testing import CliRunner

from pwconvert.cli.app import app

runner = CliRunner()
CUTS = (0.0, 0.01, 0.1, 0.3, 0.5, 0.7, 0.9, 0.99)
"""Truncation points, as fractions of the file's size."""


def _wrap(agent: Path, manifest: Path, out: Path, *extra: str):
    return runner.invoke(app, ["wrap", str(agent), str(manifest), "-o", str(out), "--no-progress", *extra])


def _refused(result, out: Path, kind: str, *needles: str) -> None:
    """Exit 2, no traceback, no bundle, and each needle in the message; counted under `kind`."""
    tally.tried(kind)
    ok = result.exit_code == 2 and "Traceback" not in result.output and not out.exists() and all(n.lower() in result.output.lower() for n in needles)
    if not ok:
        tally.failed(kind)
    assert ok, (result.exit_code, result.output, result.exception)


def _formats(folder: Path) -> dict[str, tuple[Path, dict]]:
    """The trained CartPole actor in each torch-side format, with the manifest's agent section for it."""
    from train_agent import CartPoleActor  # examples/cartpole

    actor = CartPoleActor()
    actor.load_state_dict(torch.jit.load(str(EXAMPLE_AGENT)).state_dict())
    actor.eval()
    torch.save(actor, folder / "pickled.pt")
    torch.save(actor.state_dict(), folder / "state.pt")
    torch.onnx.export(actor, (torch.zeros(2, 4),), str(folder / "agent.onnx"), input_names=["x"], dynamic_axes={"x": {0: "b"}}, opset_version=17, dynamo=False)
    return {
        "torchscript": (EXAMPLE_AGENT, {"format": "auto", "head": "head"}),
        "pickled module": (folder / "pickled.pt", {"format": "auto", "head": "head"}),
        "state dict": (folder / "state.pt", {"format": "torch", "head": "head", "factory": "train_agent:CartPoleActor"}),
        "onnx": (folder / "agent.onnx", {"format": "auto", "head": None}),
    }


@pytest.fixture
def formats(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, tuple[Path, dict]]:
    monkeypatch.syspath_prepend(str(EXAMPLE))
    return _formats(tmp_path)


@pytest.mark.parametrize("kind", ["torchscript", "pickled module", "state dict", "onnx", "sb3"])
def test_truncated_and_overwritten_checkpoints_are_refused(kind: str, formats, sb3_zoo, tmp_path: Path) -> None:
    source, section = (sb3_zoo("ppo").path, {"format": "auto", "head": None}) if kind == "sb3" else formats[kind]
    manifest = quick_manifest(tmp_path / "m.yaml", agent=section)
    data = source.read_bytes()
    damaged = [data[: int(len(data) * cut)] for cut in CUTS]
    damaged.append(bytes(np.random.default_rng(0).integers(0, 256, 64, dtype=np.uint8)) + data[64:])  # a new header
    damaged.append(bytes(np.random.default_rng(1).integers(0, 256, len(data), dtype=np.uint8)))  # noise
    trust = ["--trust-checkpoint"] if kind == "pickled module" else []
    for i, content in enumerate(damaged):
        broken = tmp_path / f"broken{i}{source.suffix}"
        broken.write_bytes(content)
        _refused(_wrap(broken, manifest, tmp_path / f"out{i}", *trust), tmp_path / f"out{i}", "corrupt checkpoints", broken.name)


def test_a_zip_cut_after_an_inner_zip_is_called_damaged(sb3_zoo, tmp_path: Path) -> None:
    """An SB3 zip cut just after policy.pth (itself a torch zip, stored) ends in that inner archive's end record."""
    import zipfile

    source = sb3_zoo("ppo").path
    with zipfile.ZipFile(source) as archive:
        inner = archive.getinfo("policy.pth")
        end = inner.header_offset + len(archive.open(inner).read()) + 30 + len(inner.filename) + len(inner.extra) + 64
    cut = tmp_path / "cut.zip"
    cut.write_bytes(source.read_bytes()[:end])
    result = _wrap(cut, quick_manifest(tmp_path / "m.yaml", agent={"format": "sb3", "head": None}), tmp_path / "out")
    assert result.exit_code == 2 and "a damaged zip archive" in result.output and "torch checkpoint" not in result.output, result.output


class _Wide(nn.Module):
    """4 observations in, 3 outputs: fits CartPole's observations but not its 2 actions."""

    def __init__(self, outputs: int = 3, inputs: int = 4) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Linear(inputs, 16), nn.Tanh())
        self.head = nn.Linear(16, outputs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.body(x))


class _NoLinear(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack([x[:, 0] - x[:, 2], x[:, 2] - x[:, 0]], dim=1)


class _SquashedAfterHead(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.head = nn.Linear(4, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.head(x)) * 3


def test_agents_and_environments_that_do_not_fit(tmp_path: Path) -> None:
    cases = []
    for name, module, env, needle in [  # each with a manifest that fits the environment
        ("wrong action count", _Wide(3), "CartPole-v1", "actions"),
        ("wrong observation size", _Wide(2, inputs=6), "CartPole-v1", "observation"),
        ("no linear layer", _NoLinear(), "CartPole-v1", "linear"),
        ("output after the head", _SquashedAfterHead(), "CartPole-v1", "head"),
        ("unknown env id", _Wide(2), "NoSuchEnv-v9", "NoSuchEnv-v9"),
        ("env without its package", _Wide(2), "ALE/NoSuchGame-v5", "ALE/NoSuchGame-v5"),
    ]:
        path = tmp_path / f"{name.replace(' ', '_')}.pt"
        torch.jit.script(module.eval()).save(str(path))
        cases.append((path, env, needle, 2))
    cases.append((EXAMPLE_AGENT, "MountainCar-v0", "observation", 3))  # a 4-input agent in a 2-observation env
    cases.append((EXAMPLE_AGENT, "Acrobot-v1", "observation", 3))  # ... and in a 6-observation one
    for i, (path, env, needle, count) in enumerate(cases):
        actions = [{"name": f"a{k}", "prototypes": [{"name": f"p{k}", "weight": 1.0, "state": {"index": k}}]} for k in range(count)]
        manifest = quick_manifest(tmp_path / f"m{i}.yaml", env={"id": env}, agent={"format": "auto", "head": None}, actions=actions)
        _refused(_wrap(path, manifest, tmp_path / f"out{i}"), tmp_path / f"out{i}", "mismatched agents and environments", needle)


class _FlakyCartPole(gym.Wrapper):
    """CartPole that raises on the 30th step of its third episode: an environment bug surfacing mid-rollout."""

    def __init__(self) -> None:
        super().__init__(gym.make("CartPole-v1"))
        self.resets, self.steps = 0, 0

    def reset(self, **kwargs):
        self.resets, self.steps = self.resets + 1, 0
        return self.env.reset(**kwargs)

    def step(self, action):
        self.steps += 1
        if self.resets == 3 and self.steps == 30:
            raise RuntimeError("physics exploded")
        return self.env.step(action)


gym.register("PWConvertFlaky-v0", entry_point=_FlakyCartPole)


def test_an_environment_that_raises_mid_rollout(tmp_path: Path) -> None:
    manifest = quick_manifest(tmp_path / "m.yaml", env={"id": "PWConvertFlaky-v0"}, data={"episodes": 6, "seed": 0, "num_envs": 1})
    result = _wrap(EXAMPLE_AGENT, manifest, tmp_path / "out")
    _refused(result, tmp_path / "out", "mismatched agents and environments", "PWConvertFlaky-v0", "RuntimeError: physics exploded", "step 29")


# --- untrusted code -----------------------------------------------------------------------------------------


class _Trace:
    """Unpickling this creates `marker`: a visible trace that code from the file ran."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _live(payload: bytes, marker: Path) -> None:
    """The payload really runs when unpickled plainly (so its absence later means it was not run)."""
    pickle.loads(payload)
    assert marker.exists()
    marker.unlink()


def _torchscript_with(payload: bytes, folder: Path) -> Path:
    """The example TorchScript archive with its data.pkl replaced by the payload."""
    target = folder / "evil_script.pt"
    with zipfile.ZipFile(EXAMPLE_AGENT) as old, zipfile.ZipFile(target, "w") as new:
        for item in old.namelist():
            new.writestr(item, payload if item.endswith("/data.pkl") else old.read(item))
    return target


def test_no_checkpoint_format_runs_code_without_trust(formats, tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    payload = pickle.dumps(_Trace(marker))
    _live(payload, marker)
    legacy = tmp_path / "legacy.pt"
    legacy.write_bytes(payload)  # torch.save's old format is a plain pickle stream
    zipped = tmp_path / "zipped.pt"
    torch.save(_Trace(marker), zipped)
    state = tmp_path / "state_with_payload.pt"
    torch.save({"body.0.weight": _Trace(marker)}, state)
    disguised = tmp_path / "agent.onnx"
    disguised.write_bytes(payload)  # named like ONNX; the format comes from the content
    cases = [
        (legacy, {"format": "auto", "head": "head"}),
        (zipped, {"format": "auto", "head": "head"}),
        (state, {"format": "torch", "head": "head", "factory": "train_agent:CartPoleActor"}),
        (disguised, {"format": "auto", "head": None}),
        (_torchscript_with(payload, tmp_path), {"format": "auto", "head": "head"}),
    ]
    for i, (path, section) in enumerate(cases):
        manifest = quick_manifest(tmp_path / f"m{i}.yaml", agent=section)
        result = _wrap(path, manifest, tmp_path / f"out{i}")
        tally.tried("checkpoints carrying code")
        if marker.exists() or result.exit_code != 2 or "Traceback" in result.output:
            tally.failed("checkpoints carrying code")
        assert not marker.exists(), f"{path.name} ran its payload"
        assert result.exit_code == 2 and "Traceback" not in result.output, result.output
    vecnormalize = tmp_path / "vecnormalize.pkl"
    vecnormalize.write_bytes(payload)
    result = _wrap(formats["torchscript"][0], quick_manifest(tmp_path / "v.yaml"), tmp_path / "outv", "--vecnormalize", str(vecnormalize))
    tally.tried("checkpoints carrying code")
    assert not marker.exists() and result.exit_code == 2, result.output


def test_a_bundle_carrying_pickles_is_never_unpickled(bundle_copy: Path, tmp_path: Path) -> None:
    """Object arrays in a bundle's .npy / .npz files are refused, even after re-sealing bundle.json."""
    from test_validate import _rehash

    from pwconvert.pipeline.validate import validate_bundle
    from pwconvert.runtime import Bundle

    marker = tmp_path / "pwned"
    state = next((bundle_copy / "prototypes").glob("*.npy"))
    np.save(state, np.array([_Trace(marker)], dtype=object), allow_pickle=True)
    vectors = dict(np.load(bundle_copy / "test_vectors.npz"))
    vectors["obs"] = np.array([_Trace(marker)], dtype=object)
    np.savez(bundle_copy / "test_vectors.npz", **vectors)
    _rehash(bundle_copy)
    report = validate_bundle(bundle_copy)
    Bundle.load(bundle_copy).explain(np.zeros(4, np.float32))
    tally.tried("checkpoints carrying code", 2)
    assert not marker.exists() and not report.passed
    failed = {c.name for c in report.failures()}
    assert {"test-vectors", "prototype-states"} <= failed, report.text()
