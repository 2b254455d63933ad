from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from conftest import EXAMPLE_MANIFEST

from pwconvert.errors import ManifestError
from pwconvert.manifest import default_name, load_manifest


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "manifest.yaml"
    path.write_text(text)
    return path


def _example(**changes) -> dict:
    data = yaml.safe_load(EXAMPLE_MANIFEST.read_text())
    data.update(changes)
    return data


def test_example_manifest_loads_with_defaults() -> None:
    m = load_manifest(EXAMPLE_MANIFEST)
    assert m.name == "cartpole"
    assert m.env.id == "CartPole-v1"
    assert m.data.episodes == 30 and m.data.steps is None and m.data.num_envs == 16
    assert [a.name for a in m.actions] == ["push left", "push right"]
    assert [(i, p.name) for i, p in m.prototypes] == [(0, "pole swinging left"), (1, "pole swinging right")]
    assert m.training.prototype_size == 16 and m.training.eps == 1e-5 and m.training.holdout == 0.2
    assert m.evaluation.episodes == 30


def test_seed_override_reaches_data_and_training() -> None:
    m = load_manifest(EXAMPLE_MANIFEST).with_seed(7)
    assert m.data.seed == 7 and m.training.seed == 7


def test_default_name_from_env_id() -> None:
    assert default_name("CartPole-v1") == "cartpole"
    assert default_name("ALE/Pong-v5") == "ale-pong"


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ManifestError, match="manifest file not found"):
        load_manifest(tmp_path / "nope.yaml")


def test_bad_yaml_names_the_line(tmp_path: Path) -> None:
    with pytest.raises(ManifestError, match=r"not valid YAML at line 2"):
        load_manifest(_write(tmp_path, "pwconvert: 1\nenv: {id: x}}\n"))


def test_unknown_key_suggests_the_right_one(tmp_path: Path) -> None:
    data = _example()
    data["actions"][0]["prototypes"][0]["wieght"] = data["actions"][0]["prototypes"][0].pop("weight")
    with pytest.raises(ManifestError) as info:
        load_manifest(_write(tmp_path, yaml.safe_dump(data)))
    message = str(info.value)
    assert "manifest.yaml" in message
    assert "actions[0].prototypes[0]" in message
    assert "did you mean 'weight'" in message


def test_wrong_type_names_the_field(tmp_path: Path) -> None:
    data = _example()
    data["training"]["epochs"] = "many"
    with pytest.raises(ManifestError, match=r"training\.epochs: \"many\" should be of type \['integer', 'null'\]"):
        load_manifest(_write(tmp_path, yaml.safe_dump(data)))


def test_bad_state_lists_the_choices(tmp_path: Path) -> None:
    data = _example()
    data["actions"][1]["prototypes"][0]["state"] = {"select": "median"}
    with pytest.raises(ManifestError, match=r"actions\[1\]\.prototypes\[0\]\.state: .* use one of \{select: confident\}, \{select: class_mean\}"):
        load_manifest(_write(tmp_path, yaml.safe_dump(data)))


def test_episodes_and_steps_are_exclusive(tmp_path: Path) -> None:
    with pytest.raises(ManifestError, match="give either 'episodes' or 'steps'"):
        load_manifest(_write(tmp_path, yaml.safe_dump(_example(data={"episodes": 3, "steps": 100}))))


def test_duplicate_prototype_names(tmp_path: Path) -> None:
    data = _example()
    data["actions"][1]["prototypes"][0]["name"] = "pole swinging left"
    with pytest.raises(ManifestError, match="prototype names must be unique"):
        load_manifest(_write(tmp_path, yaml.safe_dump(data)))


def test_missing_required_key(tmp_path: Path) -> None:
    data = _example()
    del data["env"]
    with pytest.raises(ManifestError, match=r"'env' is a required property; add it"):
        load_manifest(_write(tmp_path, yaml.safe_dump(data)))


def test_state_file_is_relative_to_the_manifest(tmp_path: Path) -> None:
    data = _example()
    data["actions"][0]["prototypes"][0]["state"] = {"file": "states/left.npy", "image": "left.png"}
    m = load_manifest(_write(tmp_path, yaml.safe_dump(data)))
    state = m.actions[0].prototypes[0].state
    assert state.kind == "file" and state.file == tmp_path / "states" / "left.npy" and state.image == tmp_path / "left.png"


def test_every_training_setting_is_in_the_schema_and_loads(tmp_path: Path) -> None:
    """A field of TrainingConfig that the schema lacks would be refused as an unknown key (training has
    additionalProperties: false), so a user could not set it."""
    import json
    from dataclasses import fields

    from pwconvert.manifest import TrainingConfig

    schema = json.loads((Path(__file__).parent.parent / "schemas" / "manifest.schema.json").read_text())
    assert {f.name for f in fields(TrainingConfig)} == set(schema["properties"]["training"]["properties"])
    m = load_manifest(_write(tmp_path, yaml.safe_dump(_example(training={"prototype_size": 16, "polish": 0}))))
    assert m.training.polish == 0 and TrainingConfig().polish > 0
