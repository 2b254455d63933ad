"""The client-neutral contract in bundle.json: canonical-JSON hashes, the input contract, the minimum onnxruntime,
and a graph that carries the explanation outputs every runtime reads."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
import pytest

from pwconvert.errors import BundleError
from pwconvert.pipeline.validate import validate_bundle
from pwconvert.runtime import OUTPUTS, Bundle
from pwconvert.runtime.canonical import canonical, number_text
from pwconvert.runtime.contract import check_onnxruntime, input_contract, minimum_onnxruntime
from pwconvert.runtime.integrity import file_hashes, integrity, meta_text
from pwconvert.spaces import ObservationSpace


@pytest.mark.parametrize(("value", "text"), [
    (500.0, "500"), (500, "500"), (1e-05, "0.00001"), (1e-07, "1e-7"), (1e21, "1e+21"), (1e20, "100000000000000000000"),
    (0.1, "0.1"), (-2.5, "-2.5"), (-0.0, "0"), (4.800000190734863, "4.800000190734863"), (5e-324, "5e-324"), (1.5e300, "1.5e+300"),
    (123456.789, "123456.789"), (2**53, "9007199254740992"),
])
def test_numbers_are_written_as_javascript_writes_them(value: float, text: str) -> None:
    assert number_text(value) == text


def test_canonical_json_sorts_keys_by_utf16_and_refuses_what_json_cannot_hold() -> None:
    value = {"b": [500.0, None, True, "é\n\u0001"], "a": 1, "\U0001F600": 2, "\uff61": 3}
    assert canonical(value) == '{"a":1,"b":[500,null,true,"é\\n\\u0001"],"😀":2,"｡":3}'  # U+1F600 is D83D DE00 in UTF-16
    for bad in (float("inf"), float("nan"), 2**60, object()):
        with pytest.raises((ValueError, TypeError)):
            canonical({"x": bad})


def test_bundle_json_hashes_are_over_canonical_json_so_500_and_500_0_hash_alike(example_wrap) -> None:
    meta = json.loads((example_wrap.bundle / "bundle.json").read_text())
    content = {k: v for k, v in meta.items() if k not in ("integrity", "run")}
    assert meta["integrity"] == {
        "scheme": "sha256-rfc8785",
        "content_sha256": hashlib.sha256(canonical(content).encode()).hexdigest(),
        "run_sha256": hashlib.sha256(canonical(meta["run"]).encode()).hexdigest(),
    }
    as_floats = json.loads(json.dumps(meta), parse_int=float)  # what a parser without integers (JavaScript) holds
    assert integrity(as_floats) == integrity(meta)


def test_the_input_contract_says_what_the_runtime_refuses() -> None:
    frames = input_contract(ObservationSpace((4, 8, 8), np.zeros((4, 8, 8)), np.full((4, 8, 8), 255.0), "uint8"))
    assert frames["dtype"] == "uint8" and frames["shape"] == ["batch", 4, 8, 8] and frames["finite"] is True
    assert frames["range"] == {"low": 0, "high": 255, "enforced": True}
    features = input_contract(ObservationSpace((3,), np.array([-1.0, -np.inf, 0.0]), np.array([1.0, np.inf, 2.0]), "float32"))
    assert features["dtype"] == "float32" and features["range"] == {"low": [-1.0, None, 0.0], "high": [1.0, None, 2.0], "enforced": False}


def test_the_minimum_onnxruntime_follows_ir_version_and_opset() -> None:
    assert minimum_onnxruntime(10, 20) == "1.18"  # IR 10: what pwconvert writes
    assert minimum_onnxruntime(9, 20) == "1.17"
    with pytest.raises(ValueError, match="extend ONNXRUNTIME_SUPPORT"):
        minimum_onnxruntime(11, 20)
    check_onnxruntime({"model": {"requires": {"onnxruntime": "1.18"}}}, "1.32.0")
    with pytest.raises(BundleError, match=r"pip install 'onnxruntime>=1.18'"):
        check_onnxruntime({"model": {"requires": {"onnxruntime": "1.18"}}}, "1.17.3")


def _reseal(bundle: Path, meta: dict) -> None:
    meta["files"] = file_hashes(bundle)
    meta["integrity"] = integrity(meta)
    (bundle / "bundle.json").write_text(meta_text(meta))


def test_a_bundle_records_its_contract_and_an_old_onnxruntime_is_refused(bundle_copy: Path) -> None:
    meta = json.loads((bundle_copy / "bundle.json").read_text())
    model = onnx.load(str(bundle_copy / "model.onnx"))
    requires = meta["model"]["requires"]
    assert requires["onnx_ir_version"] == model.ir_version and requires["onnxruntime"] == minimum_onnxruntime(model.ir_version, requires["opset"])
    assert list(meta["model"]["outputs"]) == list(OUTPUTS)
    meta["model"]["requires"]["onnxruntime"] = "99.0"
    _reseal(bundle_copy, meta)
    with pytest.raises(BundleError, match=r"model.requires.onnxruntime is 99.0"):
        Bundle.load(bundle_copy)
    meta["model"]["requires"]["opset"] -= 1
    _reseal(bundle_copy, meta)
    failed = {c.name: c.measured for c in validate_bundle(bundle_copy).checks if not c.passed}
    assert set(failed) == {"metadata"} and f"the graph is IR {model.ir_version}, opset {requires['opset'] + 1}" in failed["metadata"]


def test_a_graph_without_the_explanation_outputs_is_refused(bundle_copy: Path) -> None:
    model = onnx.load(str(bundle_copy / "model.onnx"))
    del model.graph.output[3:]  # as graphs before the explanation outputs were
    onnx.save_model(model, str(bundle_copy / "model.onnx"))
    _reseal(bundle_copy, json.loads((bundle_copy / "bundle.json").read_text()))
    with pytest.raises(BundleError, match=r"no contributions, familiarity output\(s\); it was made by an older pwconvert"):
        Bundle.load(bundle_copy)


def test_explain_reads_contributions_and_familiarity_off_the_graph(example_wrap) -> None:
    bundle = Bundle.load(example_wrap.bundle)
    obs = np.load(bundle.prototypes[0].state)
    out = dict(zip(OUTPUTS, bundle.session.run(list(OUTPUTS), {"obs": obs[None].astype(np.float32)})))
    why = bundle.explain(obs)
    np.testing.assert_array_equal(why.contributions, out["contributions"][0])
    assert why.familiarity == float(out["familiarity"][0])
    weights = np.array([p.weight for p in bundle.prototypes], np.float32)
    np.testing.assert_allclose(why.contributions, weights * why.similarities, rtol=1e-5, atol=1e-5)
    assert why.familiarity == pytest.approx(float(why.similarities.mean()), abs=1e-5)
    assert bundle.unfamiliar(obs[None]).tolist() == [why.familiarity < bundle.familiarity_threshold]
