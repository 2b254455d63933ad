from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
from agents_for_tests import MLPAgent
from conftest import EXAMPLE_AGENT
from onnx import numpy_helper
from typer.testing import CliRunner

from pwconvert.cli.app import app
from pwconvert.pipeline.validate import validate_bundle
from pwconvert.runtime.integrity import file_hashes, integrity, meta_text

runner = CliRunner()


def _failed(path: Path) -> dict[str, str]:
    return {c.name: c.measured for c in validate_bundle(path).checks if not c.passed}


def _rehash(path: Path, meta: dict | None = None) -> None:
    """What a thorough tamperer does: re-hash every file and re-seal bundle.json, so only the deeper checks can notice."""
    meta = json.loads((path / "bundle.json").read_text()) if meta is None else meta
    meta["files"] = file_hashes(path)
    meta["integrity"] = integrity(meta)
    (path / "bundle.json").write_text(meta_text(meta))


def test_the_example_bundle_passes_every_check(example_wrap) -> None:
    report = validate_bundle(example_wrap.bundle)
    assert report.passed, report.text()
    assert [c.name for c in report.checks] == [
        "schema", "sha256", "onnx-checker", "metadata", "interface", "test-vectors", "test-vectors-json", "prototype-states", "weights",
        "action-space",
    ]
    assert all(c.line().startswith("PASS") for c in report.checks)


def test_cli_prints_one_line_per_check_and_exits_0(example_wrap) -> None:
    result = runner.invoke(app, ["validate", str(example_wrap.bundle)])
    assert result.exit_code == 0, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 11 and lines[-1].endswith("bundle is valid")
    assert "test-vectors" in lines[5] and "tolerance" in lines[5]


def test_a_changed_prototype_image_fails_the_hash_check(bundle_copy: Path) -> None:
    image = next((bundle_copy / "prototypes").glob("*.png"))
    image.write_bytes(image.read_bytes() + b"x")
    failed = _failed(bundle_copy)
    assert set(failed) == {"sha256"} and f"{image.relative_to(bundle_copy).as_posix()}: sha256 differs" in failed["sha256"]
    result = runner.invoke(app, ["validate", str(bundle_copy)])
    assert result.exit_code == 1 and "FAIL  sha256" in result.output and "1 check(s) failed" in result.output


def test_an_added_file_fails(bundle_copy: Path) -> None:
    (bundle_copy / "extra.onnx").write_bytes(b"payload")
    assert "extra.onnx: not listed in bundle.json" in _failed(bundle_copy)["sha256"]


@pytest.mark.parametrize(("size", "own", "passes"), [
    (52.0, 11.29, True),  # a wrapped LunarLander DQN's largest prototype: float32 error of h - p, slope 1/eps
    (1.0, 11.29, False),  # the same gap on a unit-size prototype is more than float32 error
    (52.0, 5.0, False),  # a prototype that does not come from its state
])
def test_prototype_states_allows_float32_error_that_grows_with_the_prototype(tmp_path: Path, size: float, own: float, passes: bool) -> None:
    from types import SimpleNamespace

    from pwconvert.pipeline.validate import _prototypes

    eps = 1e-5
    target = float(np.log(1 / eps))
    for name in ("a.npy", "b.npy"):
        np.save(tmp_path / name, np.zeros(3, np.float32))
    prototypes = np.zeros((2, 50), np.float32)
    prototypes[:, 0] = [1.0, size]
    meta = {"observation_space": {"shape": [3]}, "prototypes": [{"state": "a.npy"}, {"state": "b.npy"}], "model": {"similarity_eps": eps}}
    ctx = SimpleNamespace(path=tmp_path, meta=meta, vectors={"prototypes": prototypes},
                          run=lambda states: {"similarities": np.array([[target, 0.0], [0.0, own]])})
    passed, measured, _ = _prototypes(ctx)
    assert passed == passes, measured


def test_altered_weights_in_the_graph_are_caught_even_after_rehashing(bundle_copy: Path) -> None:
    model = onnx.load(str(bundle_copy / "model.onnx"))
    tensor = next(t for t in model.graph.initializer if t.name == "pwnet/w2")  # the second layers of the heads
    values = numpy_helper.to_array(tensor).copy()
    values += np.random.default_rng(0).normal(0, 0.1, values.shape).astype(np.float32)
    tensor.CopyFrom(numpy_helper.from_array(values, tensor.name))
    onnx.save_model(model, str(bundle_copy / "model.onnx"))
    _rehash(bundle_copy)
    failed = _failed(bundle_copy)
    assert set(failed) == {"test-vectors", "test-vectors-json", "prototype-states"}


@pytest.mark.parametrize(("part", "problem"), [
    ("tolerance", "familiarity: tolerances are not the float32-aware ones"),
    ("expected", "familiarity: expected values differ from test_vectors.npz"),
])
def test_a_resealed_test_vectors_json_that_disagrees_with_the_npz_is_caught(bundle_copy: Path, part: str, problem: str) -> None:
    """Clients in other languages trust test_vectors.json alone: a wider tolerance or another expected value fails."""
    from pwconvert.pipeline.vectors import decode, encode

    path = bundle_copy / "test_vectors.json"
    document = json.loads(path.read_text())
    entry = document["outputs"]["familiarity"][part]
    values = decode(entry)
    values[3] = values[3] * 10 + 1
    entry.update(encode(values))
    path.write_text(json.dumps(document))
    _rehash(bundle_copy)
    failed = _failed(bundle_copy)
    assert set(failed) == {"test-vectors-json"} and problem in failed["test-vectors-json"]
    if part == "expected":
        assert "familiarity: 1 entries beyond their tolerance" in failed["test-vectors-json"]


def test_weights_file_that_disagrees_with_the_graph_is_caught(bundle_copy: Path) -> None:
    from safetensors.numpy import load_file, save_file

    tensors = load_file(str(bundle_copy / "weights.safetensors"))
    tensors["prototypes"] = tensors["prototypes"] + 0.5
    save_file(tensors, str(bundle_copy / "weights.safetensors"))
    _rehash(bundle_copy)
    assert set(_failed(bundle_copy)) == {"weights"}


def test_a_changed_weight_in_bundle_json_is_caught(bundle_copy: Path) -> None:
    meta = json.loads((bundle_copy / "bundle.json").read_text())
    meta["prototypes"][0]["weight"] = -1.0
    (bundle_copy / "bundle.json").write_text(json.dumps(meta))
    failed = _failed(bundle_copy)
    assert "bundle.json: content_sha256 differs" in failed["sha256"] and "not the text pwconvert wrote" in failed["sha256"]
    _rehash(bundle_copy, meta)  # re-sealed: the graph's own metadata still disagrees
    failed = _failed(bundle_copy)
    assert set(failed) == {"metadata"} and "prototype_weights" in failed["metadata"]


def test_a_broken_bundle_json_fails_every_check_without_crashing(bundle_copy: Path) -> None:
    (bundle_copy / "bundle.json").write_text("{not json")
    report = validate_bundle(bundle_copy)
    assert not report.passed
    assert all("not valid JSON" in c.measured for c in report.failures() if c.name in ("schema", "sha256", "metadata"))
    result = runner.invoke(app, ["validate", str(bundle_copy)])
    assert result.exit_code == 1 and "Traceback" not in result.output


def test_a_missing_model_fails(bundle_copy: Path) -> None:
    (bundle_copy / "model.onnx").unlink()
    failed = _failed(bundle_copy)
    assert "model.onnx: missing" in failed["sha256"] and "onnx-checker" in failed


def test_a_path_that_is_not_a_bundle_exits_2(tmp_path: Path) -> None:
    result = runner.invoke(app, ["validate", str(tmp_path / "nowhere.pwnet")])
    assert result.exit_code == 2 and "no such bundle directory" in result.output


def test_agent_check_passes_for_the_source_agent(example_wrap) -> None:
    report = validate_bundle(example_wrap.bundle, agent=EXAMPLE_AGENT, episodes=3)
    assert report.passed, report.text()
    fidelity = next(c for c in report.checks if c.name == "agent-fidelity")
    assert "fresh states" in fidelity.measured and "the recorded on-policy accuracy" in fidelity.tolerance


@pytest.mark.parametrize(("rate", "n", "passes"), [(0.96, 50, True), (0.90, 50, False), (0.97, 4000, False), (0.985, 4000, True)])
def test_the_fresh_accuracy_bound_allows_sampling_noise_and_nothing_more(rate: float, n: int, passes: bool) -> None:
    """Against a recorded accuracy of 1.0 (allowed: 0.98): two misses in 50 states are noise, 3% of 4000 are not."""
    from pwconvert.pipeline.validate import ACCURACY_DROP, CONFIDENCE_Z, wilson_upper

    assert (wilson_upper(rate, n, CONFIDENCE_Z) >= 1.0 - ACCURACY_DROP) == passes


def test_agent_check_fails_for_another_agent(example_wrap, tmp_path: Path) -> None:
    import torch

    other = tmp_path / "other.pt"
    torch.jit.script(MLPAgent(seed=5).eval()).save(str(other))
    report = validate_bundle(example_wrap.bundle, agent=other, episodes=2)
    failed = {c.name for c in report.failures()}
    assert failed == {"agent-source", "agent-fidelity"}


@pytest.mark.parametrize("flag", ["--agent"])
def test_cli_agent_option_missing_file_exits_2(example_wrap, tmp_path: Path, flag: str) -> None:
    result = runner.invoke(app, ["validate", str(example_wrap.bundle), flag, str(tmp_path / "missing.pt")])
    assert result.exit_code == 2 and "file not found" in result.output
