"""End to end through the command line, and the errors a user sees."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import EXAMPLE_AGENT, EXAMPLE_MANIFEST, quick_manifest
from typer.testing import CliRunner

from pwconvert.cli.app import app
from pwconvert.errors import ExportError

runner = CliRunner()


def test_wrap_validate_and_run_the_example_end_to_end(tmp_path: Path, wide_console: None) -> None:
    """The README's main job, then the bundle in onnxruntime against the black box on 30 seeded episodes."""
    from pwconvert.agents import load_black_box
    from pwconvert.manifest import load_manifest
    from pwconvert.pipeline.collect import run_episodes
    from pwconvert.pipeline.envs import make_env, spaces_of
    from pwconvert.runtime import Bundle

    result = runner.invoke(app, ["wrap", str(EXAMPLE_AGENT), str(EXAMPLE_MANIFEST), "-o", str(tmp_path)])
    assert result.exit_code == 0, result.output
    bundle_dir = tmp_path / "cartpole.pwnet"
    assert f"bundle: {bundle_dir}" in result.output.replace("\n", "")
    assert "on-policy accuracy" in result.output and "held-out accuracy" in result.output and "time: all stages" in result.output
    assert "reward minus black box (paired by seed)" in result.output
    assert runner.invoke(app, ["validate", str(bundle_dir)]).exit_code == 0

    meta = json.loads((bundle_dir / "bundle.json").read_text())
    assert meta["metrics"]["fidelity"]["test"] >= 0.985  # the paper: 98.69%
    assert meta["metrics"]["fidelity"]["on_policy"] >= 0.99  # on the bundle's own trajectories (issue 13's bar)
    assert meta["metrics"]["export"]["max_abs_diff"]["similarities"] < 1e-3
    evaluation = meta["metrics"]["evaluation"]  # every CartPole episode ends, so every one is paired
    assert evaluation["reward_difference"]["episodes"] == evaluation["episodes"]
    card = (bundle_dir / "README.md").read_text()
    assert "| reward, this bundle minus the black box (paired by seed) |" in card
    score = evaluation["on_policy"]  # where the bundle disagrees, its worst episodes are named in bundle.json and the card
    assert score["se"] >= 0 and bool(score["worst_episodes"]) == (score["value"] < 1)
    assert all(evaluation["seed"] <= w["seed"] < evaluation["seed"] + evaluation["episodes"] for w in score["worst_episodes"])
    assert ("worst of 30 episodes" in card) == bool(score["worst_episodes"])
    rounds = meta["metrics"]["dagger"]["rounds"]  # the table and the card show the rounds as DAgger compared them
    assert len(rounds) > 1 and all(0 <= r["per_episode"]["value"] <= 1 and r["per_episode"]["se"] >= 0 for r in rounds)
    assert " -> ".join(f"{100 * r['per_episode']['value']:.2f}%" for r in rounds) in result.output
    assert " → ".join(f"{100 * r['per_episode']['value']:.2f}%" for r in rounds) in card

    manifest = load_manifest(EXAMPLE_MANIFEST)
    bundle = Bundle.load(bundle_dir)
    ours = run_episodes(manifest.env, lambda obs: (bundle.act(obs), {}), seed=500, episodes=30)
    _, space = spaces_of(make_env(manifest.env), manifest.env)
    black_box = load_black_box(EXAMPLE_AGENT, manifest.agent, bundle.observation_space)
    actions = black_box.action_map(space)
    theirs = run_episodes(manifest.env, lambda obs: black_box.act(obs, actions), seed=500, episodes=30)
    assert ours.return_stats()["mean"] >= 0.97 * theirs.return_stats()["mean"]
    expected, _ = black_box.act(ours.obs, actions)
    assert space.fidelity(ours.actions, expected) >= 0.985


def test_inspect_shows_the_split(torchscript_agent: Path) -> None:
    result = runner.invoke(app, ["inspect", str(torchscript_agent), "--env", "CartPole-v1"])
    assert result.exit_code == 0, result.output
    for text in ("torchscript", "head (32 -> 2)", "latent size", "(4,) float32", "discrete"):
        assert text in result.output


def test_inspect_without_an_env_reads_the_input_size_off_the_first_layer(torchscript_agent: Path) -> None:
    result = runner.invoke(app, ["inspect", str(torchscript_agent)])
    assert result.exit_code == 0, result.output
    assert "(4,) (the graph's input)" in result.output and "random inputs" in result.output


def test_inspect_a_state_dict_and_an_onnx_file(tmp_path: Path) -> None:
    import torch
    from agents_for_tests import MLPAgent

    torch.save(MLPAgent().state_dict(), tmp_path / "weights.pt")
    torch.onnx.export(MLPAgent().eval(), (torch.zeros(2, 4),), str(tmp_path / "agent.onnx"), dynamic_axes={"obs": {0: "b"}}, input_names=["obs"], dynamo=False)
    for args in (["weights.pt", "--factory", "agents_for_tests:build_mlp_agent"], ["agent.onnx"]):
        result = runner.invoke(app, ["inspect", str(tmp_path / args[0]), *args[1:], "--env", "CartPole-v1"])
        assert result.exit_code == 0, result.output
        text = " ".join(result.output.split())
        for field in ("head (32 -> 2)", "latent size │ 32", "(4,) float32", "'discrete', 'n': 2"):
            assert field in text, field


def _example_agent_as(kind: str, folder: Path) -> tuple[Path, dict]:
    """The trained example agent re-saved in another format, with the manifest's agent section for it."""
    import torch
    from train_agent import CartPoleActor  # examples/cartpole, on sys.path for these tests

    actor = CartPoleActor()
    actor.load_state_dict(torch.jit.load(str(EXAMPLE_AGENT)).state_dict())
    actor.eval()
    if kind == "onnx":
        path = folder / "agent.onnx"
        torch.onnx.export(actor, (torch.zeros(2, 4),), str(path), input_names=["x"], dynamic_axes={"x": {0: "b"}}, opset_version=17, dynamo=False)
        return path, {"format": "onnx", "head": None}
    if kind == "pickled module":
        path = folder / "agent.pt"
        torch.save(actor, path)
        return path, {"format": "torch", "head": "head"}
    path = folder / "weights.pt"
    torch.save(actor.state_dict(), path)
    return path, {"format": "torch", "head": "head", "factory": "train_agent:CartPoleActor"}


@pytest.mark.parametrize("kind", ["pickled module", "state dict", "onnx"])
def test_the_example_agent_in_every_torch_format_wraps_and_validates(kind: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(EXAMPLE_AGENT.parent))
    path, section = _example_agent_as(kind, tmp_path)
    manifest = quick_manifest(tmp_path / "m.yaml", agent=section)
    trust = ["--trust-checkpoint"] if kind == "pickled module" else []
    result = runner.invoke(app, ["wrap", str(path), str(manifest), "-o", str(tmp_path / "out"), "--no-progress", *trust])
    assert result.exit_code == 0, result.output
    bundle = tmp_path / "out" / "cartpole.pwnet"
    check = runner.invoke(app, ["validate", str(bundle), "--agent", str(path), "--episodes", "2", *trust])
    assert check.exit_code == 0, check.output
    meta = json.loads((bundle / "bundle.json").read_text())
    assert meta["source_agent"]["format"] == section["format"] and meta["source_agent"]["latent_size"] == 64


def test_pickled_agent_needs_the_trust_flag(pickled_agent: Path, tmp_path: Path) -> None:
    actions = [  # a random network may never choose one of the actions, so no class_mean here
        {"name": "left", "prototypes": [{"name": "first state", "weight": 1.0, "state": {"index": 0}}]},
        {"name": "right", "prototypes": [{"name": "second state", "weight": 1.0, "state": {"index": 1}}]},
    ]
    manifest = quick_manifest(tmp_path / "m.yaml", agent={"format": "auto", "head": None}, actions=actions)
    out = tmp_path / "out"
    refused = runner.invoke(app, ["wrap", str(pickled_agent), str(manifest), "-o", str(out), "--no-progress"])
    assert refused.exit_code == 2
    assert "--trust-checkpoint" in refused.output and "Traceback" not in refused.output
    assert not out.exists()
    trusted = runner.invoke(app, ["wrap", str(pickled_agent), str(manifest), "-o", str(out), "--trust-checkpoint", "--no-progress"])
    assert trusted.exit_code == 0, trusted.output
    assert (out / "cartpole.pwnet" / "model.onnx").is_file()


def test_bad_manifest_is_one_paragraph_and_exit_2(tmp_path: Path) -> None:
    manifest = quick_manifest(tmp_path / "m.yaml", training={"epochs": "ten"})
    result = runner.invoke(app, ["wrap", str(EXAMPLE_AGENT), str(manifest), "-o", str(tmp_path / "out")])
    assert result.exit_code == 2
    assert "m.yaml" in result.output and "training.epochs" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "out").exists()


def test_failure_late_in_the_pipeline_leaves_no_bundle(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import pwconvert.pipeline.wrap as wrap_module

    def broken(*args, **kwargs):
        raise ExportError("the ONNX graph does not reproduce the torch wrapper (injected)")

    monkeypatch.setattr(wrap_module, "check_export", broken)
    out = tmp_path / "out"
    result = runner.invoke(app, ["wrap", str(EXAMPLE_AGENT), str(quick_manifest(tmp_path / "m.yaml")), "-o", str(out), "--no-progress"])
    assert result.exit_code == 2 and "injected" in result.output
    assert not out.exists() or list(out.iterdir()) == []


def test_seed_option_changes_the_data(tmp_path: Path) -> None:
    manifest = quick_manifest(tmp_path / "m.yaml")
    for seed in (1, 2):
        result = runner.invoke(app, ["wrap", str(EXAMPLE_AGENT), str(manifest), "-o", str(tmp_path / str(seed)), "--seed", str(seed), "--no-progress"])
        assert result.exit_code == 0, result.output
    first, second = (json.loads((tmp_path / s / "cartpole.pwnet" / "bundle.json").read_text()) for s in ("1", "2"))
    assert first["data"]["seed"] == 1 and second["training"]["seed"] == 2
    assert first["prototypes"][0]["dataset_index"] != second["prototypes"][0]["dataset_index"] or first["data"]["states"] != second["data"]["states"]


def test_version() -> None:
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and result.output.startswith("pwconvert ")


def test_continuous_actions_end_to_end(tmp_path: Path) -> None:
    """Pendulum-v1 (Box action in [-2, 2]): ideal +/- prototypes, clipping inside the graph, MSE fidelity."""
    import torch
    from agents_for_tests import MLPAgent

    from pwconvert.runtime import Bundle

    agent = tmp_path / "pendulum.pt"
    torch.jit.script(MLPAgent(n_in=3, n_out=1, seed=2).eval()).save(str(agent))
    manifest = quick_manifest(
        tmp_path / "pendulum.yaml",
        name="pendulum",
        env={"id": "Pendulum-v1"},
        agent={"format": "torchscript", "head": None},
        data={"episodes": 5, "seed": 0},
        actions=[{
            "name": "torque",
            "activation": "identity",
            "prototypes": [
                {"name": "push clockwise", "weight": 1.0, "state": {"ideal": [2.0]}},
                {"name": "push anticlockwise", "weight": -1.0, "state": {"ideal": [-2.0]}},
            ],
        }],
        training={"prototype_size": 8, "epochs": 5, "batch_size": 64, "seed": 0},
    )
    result = runner.invoke(app, ["wrap", str(agent), str(manifest), "-o", str(tmp_path / "out"), "--no-progress"])
    assert result.exit_code == 0, result.output
    bundle_dir = tmp_path / "out" / "pendulum.pwnet"
    assert runner.invoke(app, ["validate", str(bundle_dir)]).exit_code == 0
    meta = json.loads((bundle_dir / "bundle.json").read_text())
    assert meta["metrics"]["fidelity"]["metric"] == "mse"
    assert meta["actions"][0] == {"name": "torque", "activation": "identity", "low": -2.0, "high": 2.0}
    bundle = Bundle.load(bundle_dir)
    far = np.array([[1.0, 0.0, 40.0], [-1.0, 0.0, -40.0]], np.float32)  # far outside the data: still clipped
    actions = bundle.act(far)
    assert actions.shape == (2, 1) and actions.dtype == np.float32 and np.all(np.abs(actions) <= 2.0)
    why = bundle.explain(far[0])
    assert len(why.deciding) == 1 and why.deciding[0].action == 0


def _text(result, stream: str = "output") -> str:
    """The command's output (stdout and stderr; or one of them) as one line: rich wraps tables and long paths."""
    return " ".join(getattr(result, stream).split())


def test_the_parent_of_a_bundle_is_refused_with_the_bundle_it_holds(example_wrap, tmp_path: Path) -> None:
    """`wrap -o out/` then `validate out/` (issue 14): exit 2, one paragraph naming out/NAME.pwnet, no FAIL lines."""
    bundle = example_wrap.bundle
    before = (bundle / "bundle.json").read_text()
    for args in (["validate", str(bundle.parent)], ["evaluate", str(bundle.parent), "--episodes", "1"],
                 ["explain", str(bundle.parent), "--episode", "-o", str(tmp_path / "e.gif")]):
        result = runner.invoke(app, args)
        text = _text(result)
        assert result.exit_code == 2, (args, result.output)
        assert f"did you mean {bundle}?" in text and "not a pwconvert bundle" in text, text
        assert "FAIL" not in text and "Errno" not in text and "Traceback" not in text
        assert result.output.count("error:") == 1
    assert (bundle / "bundle.json").read_text() == before and not (tmp_path / "e.gif").exists()
    inside = runner.invoke(app, ["validate", str(bundle / "model.onnx")])
    assert inside.exit_code == 2 and f"did you mean {bundle}?" in _text(inside)


def test_a_bundle_given_as_the_agent_is_named_with_its_source(example_wrap, tmp_path: Path) -> None:
    """A bundle directory or its model.onnx as AGENT (or --agent): not "not found" or "ArgMax" but what to pass."""
    import shutil

    bundle = example_wrap.bundle
    manifest = quick_manifest(tmp_path / "m.yaml")
    loose = tmp_path / "model.onnx"  # a copy away from its bundle.json
    shutil.copy(bundle / "model.onnx", loose)
    cases = [
        ["wrap", str(bundle), str(manifest), "-o", str(tmp_path / "out"), "--no-progress"],
        ["wrap", str(bundle / "model.onnx"), str(manifest), "-o", str(tmp_path / "out"), "--no-progress"],
        ["inspect", str(bundle)],
        ["inspect", str(bundle / "model.onnx")],
        ["validate", str(bundle), "--agent", str(bundle)],
        ["validate", str(bundle), "--agent", str(bundle / "model.onnx")],
        ["evaluate", str(bundle), "--agent", str(bundle / "model.onnx"), "--no-record"],
    ]
    for args in cases:
        result = runner.invoke(app, args)
        text = _text(result)
        assert result.exit_code == 2, (args, result.output)
        assert "pwconvert bundle" in text and "not an agent" in text, text
        assert "source_agent.file 'agent.pt'" in text, text  # bundle.json records which checkpoint it was made from
        assert "not found" not in text and "ArgMax" not in text and "FAIL" not in text
    assert not (tmp_path / "out").exists()
    result = runner.invoke(app, ["inspect", str(loose)])
    assert result.exit_code == 2 and "pwconvert bundle's model.onnx, not an agent" in _text(result)
    assert "source_agent" in _text(result)


def test_swapped_agent_and_manifest_are_pointed_out(tmp_path: Path) -> None:
    manifest = quick_manifest(tmp_path / "m.yaml")
    for command, option in (("wrap", ["-o", str(tmp_path / "out")]), ("compare", ["--runs", "1"])):
        result = runner.invoke(app, [command, str(manifest), str(EXAMPLE_AGENT), *option])
        text = _text(result)
        assert result.exit_code == 2, result.output
        assert "AGENT and MANIFEST look swapped" in text and f"run pwconvert {command} {EXAMPLE_AGENT} {manifest}" in text, text
        assert "not a text file" not in text and "Traceback" not in text
    assert not (tmp_path / "out").exists()
    as_agent = runner.invoke(app, ["inspect", str(manifest)])
    assert as_agent.exit_code == 2 and "this is a pwconvert manifest" in _text(as_agent)


def test_evaluate_says_what_it_rewrote_in_the_bundle(bundle_copy: Path) -> None:
    recorded = runner.invoke(app, ["evaluate", str(bundle_copy), "--episodes", "2", "--json"])
    assert recorded.exit_code == 0, recorded.output
    assert json.loads(recorded.stdout)["episodes"] == 2  # the line is on stderr: stdout stays one JSON document
    line = _text(recorded, "stderr")
    assert f"updated {bundle_copy}" in line and all(name in line for name in ("bundle.json", "README.md", "report.html", "--no-record"))
    before = {p: p.read_bytes() for p in bundle_copy.rglob("*") if p.is_file()}
    untouched = runner.invoke(app, ["evaluate", str(bundle_copy), "--episodes", "2", "--no-record"])
    assert untouched.exit_code == 0 and "updated" not in untouched.output
    assert {p: p.read_bytes() for p in bundle_copy.rglob("*") if p.is_file()} == before


def test_long_steps_show_progress_only_on_a_terminal(example_wrap, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """explain --episode and validate --agent show bars on stderr when it is a terminal, and nothing otherwise."""
    import pwconvert.cli.app as cli

    bundle = example_wrap.bundle
    replay = ["explain", str(bundle), "--episode", "--max-steps", "3", "-o", str(tmp_path / "e.gif")]
    check = ["validate", str(bundle), "--agent", str(EXAMPLE_AGENT), "--episodes", "2"]
    for args in (replay, check):  # CliRunner's stderr is not a terminal: no progress
        quiet = runner.invoke(app, args)
        assert quiet.exit_code == 0, quiet.output
        assert quiet.stderr == "" and "━" not in quiet.output and "loading the agent" not in quiet.output
    monkeypatch.setattr(cli, "_show_progress", lambda enabled: enabled)  # as if stderr were a terminal
    shown = runner.invoke(app, replay)
    assert shown.exit_code == 0, shown.output
    assert "episode" in shown.stderr and "writing GIF" in shown.stderr and "3/3" in shown.stderr and "return" in shown.stderr
    assert "━" not in shown.stdout and (tmp_path / "e.gif").is_file() and not list(tmp_path.glob(".*.partial"))
    shown = runner.invoke(app, check)
    assert shown.exit_code == 0, shown.output
    assert "loading the agent" in shown.stderr and "episodes" in shown.stderr and "2/2" in shown.stderr
    for args in (replay, check):
        off = runner.invoke(app, [*args, "--no-progress"])
        assert off.exit_code == 0 and off.stderr == "", off.output


def test_wrap_shows_the_load_and_export_stages(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import pwconvert.cli.app as cli

    monkeypatch.setattr(cli, "_show_progress", lambda enabled: enabled)
    manifest = quick_manifest(tmp_path / "m.yaml", data={"episodes": 3, "seed": 0}, evaluation={"episodes": 0},
                              training={"prototype_size": 8, "epochs": 1, "batch_size": 256, "seed": 0, "dagger": 0})
    result = runner.invoke(app, ["wrap", str(EXAMPLE_AGENT), str(manifest), "-o", str(tmp_path / "out")])
    assert result.exit_code == 0, result.output
    for stage in ("loading the agent", "collecting", "training", "exporting"):
        assert stage in result.stderr, stage
    assert "done loading the agent" in result.stderr and "done exporting" in result.stderr
    assert "loading the agent" not in result.stdout and "collecting" not in result.stdout


@pytest.mark.parametrize("command", [[], ["wrap"], ["validate"], ["evaluate"], ["compare"], ["init"], ["explain"], ["inspect"]])
def test_help_shows_flags_without_a_metavar_and_arguments_in_capitals(command: list[str]) -> None:
    result = runner.invoke(app, [*command, "--help"], env={"COLUMNS": "150"})
    assert result.exit_code == 0, result.output
    assert "<bool>" not in result.output
    usage = next(line for line in result.output.splitlines() if "Usage:" in line)
    assert "{" not in usage and "}" not in usage
    expected = {"wrap": "AGENT MANIFEST", "compare": "AGENT MANIFEST", "validate": "BUNDLE", "evaluate": "BUNDLE", "init": "AGENT",
                "explain": "BUNDLE [OBS]", "inspect": "AGENT"}
    if command:
        assert usage.split()[-len(expected[command[0]].split()):] == expected[command[0]].split(), usage
    flags = [line for line in result.output.splitlines() if "--help" in line or "--trust-checkpoint" in line or "--force" in line]
    assert flags and all("<" not in line for line in flags), flags


def test_the_peak_memory_reported_is_the_process_own_not_its_parents() -> None:
    """A wrap started from a process that once held 2 GB (a benchmark, a notebook) reports its own peak: getrusage's
    maxrss, on Linux, carries the parent's over into the child."""
    import subprocess
    import sys

    child = "from pwconvert.pipeline.wrap import peak_rss_mb; print(peak_rss_mb())"
    parent = ("import subprocess, sys\n"
              "big = bytearray(2 * 2**30)\n"
              "for i in range(0, len(big), 4096): big[i] = 1\n"
              "del big\n"
              f"print(subprocess.run([sys.executable, '-c', {child!r}], capture_output=True, text=True, check=True).stdout)")
    done = subprocess.run([sys.executable, "-c", parent], capture_output=True, text=True, check=True, timeout=120)
    assert 10 < float(done.stdout.split()[-1]) < 1024
