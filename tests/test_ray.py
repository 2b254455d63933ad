"""`data.backend: ray` on a local Ray instance: the same data as the local backend, and bad input refused."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import EXAMPLE_AGENT, quick_manifest
from typer.testing import CliRunner

from pwconvert.cli.app import app
from pwconvert.manifest import load_manifest
from pwconvert.pipeline.envs import make_env, spaces_of
from pwconvert.pipeline.ray_source import shards
from pwconvert.pipeline.sources import collect_black_box

runner = CliRunner()
FIELDS = ("obs", "actions", "executed", "explored", "episode", "step", "episode_seeds", "episode_returns", "episode_lengths", "rewards", "final_obs")


def test_ray_collects_what_the_local_backend_does(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    from pwconvert.agents import load_black_box

    data = {"episodes": 7, "seed": 4, "num_envs": 4, "epsilon": 0.1}
    local = load_manifest(quick_manifest(tmp_path / "local.yaml", data=data))
    on_ray = load_manifest(quick_manifest(tmp_path / "ray.yaml", data={**data, "backend": "ray", "processes": 3}))
    env = make_env(local.env)
    observation, action_space = spaces_of(env, local.env)
    env.close()
    black_box = load_black_box(EXAMPLE_AGENT, local.agent, observation, False)
    actions = black_box.action_map(action_space)
    ours, theirs = collect_black_box(black_box, local, actions, False), collect_black_box(black_box, on_ray, actions, False)
    for field in FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(theirs, field)), np.asarray(getattr(ours, field)), err_msg=field)
    for key in ("latents", "outputs"):
        np.testing.assert_array_equal(theirs.extras[key], ours.extras[key])


def test_shards_are_contiguous_and_cover_every_episode() -> None:
    assert shards(7, 3) == [(0, 3), (3, 2), (5, 2)]
    assert shards(2, 5) == [(0, 1), (1, 1)]


def _exits_2(tmp_path: Path, data: dict, *extra: str) -> str:
    tmp_path.mkdir(parents=True, exist_ok=True)
    manifest = quick_manifest(tmp_path / "bad.yaml", data=data)
    result = runner.invoke(app, ["wrap", str(EXAMPLE_AGENT), str(manifest), "-o", str(tmp_path / "out"), "--no-progress", *extra])
    assert result.exit_code == 2, (result.output, result.exception)
    assert "Traceback" not in result.output and not (tmp_path / "out").exists()
    return " ".join(result.output.split())


def test_without_ray_installed_the_message_says_how(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    text = _exits_2(tmp_path, {"episodes": 2, "backend": "ray"})
    assert "data.backend: ray needs the ray package" in text and "pip install" in text


def test_ray_refuses_a_step_budget_and_a_dataset(tmp_path: Path) -> None:
    assert "give data.episodes instead of data.steps" in _exits_2(tmp_path / "a", {"steps": 200, "backend": "ray"})
    assert "remove one of the two" in _exits_2(tmp_path / "b", {"minari": "x/y-v0", "backend": "ray"})
    assert "set data.backend: ray" in _exits_2(tmp_path / "c", {"episodes": 2}, "--ray-address", "auto")


def test_the_schema_lists_exactly_the_data_keys_and_backends() -> None:
    import dataclasses
    import json

    from pwconvert.manifest import DataSpec
    from pwconvert.pipeline.sources import SOURCES

    data = json.loads((Path(__file__).parent.parent / "schemas" / "manifest.schema.json").read_text())["properties"]["data"]["properties"]
    not_keys = {"ray_address"}  # set by the CLI's --ray-address
    assert set(data) == {f.name for f in dataclasses.fields(DataSpec)} - not_keys
    assert set(data["backend"]["enum"]) == set(SOURCES) - {"minari"}  # minari is chosen by data.minari
