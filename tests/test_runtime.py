from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from pwconvert.errors import BundleError
from pwconvert.runtime import Bundle


def test_importing_the_runtime_loads_neither_torch_nor_gymnasium() -> None:
    code = "import sys, pwconvert.runtime; print(sorted(m for m in ('torch', 'gymnasium', 'onnx', 'jsonschema') if m in sys.modules))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"


def test_act_and_run_agree_with_plain_onnxruntime(example_wrap) -> None:
    bundle = Bundle.load(example_wrap.bundle)
    obs = np.load(example_wrap.bundle / "test_vectors.npz")["obs"]
    plain = ort.InferenceSession(str(example_wrap.bundle / "model.onnx")).run(None, {"obs": obs})
    out = bundle.run(obs)
    np.testing.assert_array_equal(out["action"], plain[0])
    np.testing.assert_allclose(out["similarities"], plain[2], rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(bundle.act(obs), plain[0])
    single = bundle.act(obs[0])
    assert isinstance(single, int) and single == plain[0][0]


def test_explain_reads_the_decision_off_the_network(example_wrap) -> None:
    bundle = Bundle.load(example_wrap.bundle)
    assert [p.name for p in bundle.prototypes] == ["pole swinging left", "pole swinging right"]
    for proto in bundle.prototypes:
        why = bundle.explain(np.load(proto.state))
        assert why.action == proto.action  # at its own state, a prototype decides for its own action
        assert why.most_similar == proto and why.deciding == (proto,)
        assert why.similarities[proto.index] == pytest.approx(np.log(1e5), abs=1e-3)
        np.testing.assert_allclose(why.contributions, [p.weight for p in bundle.prototypes] * why.similarities)
        assert proto.image.is_file()
    obs = np.load(example_wrap.bundle / "test_vectors.npz")["obs"][5]
    why = bundle.explain(obs)
    assert why.action == int(np.argmax(why.action_values))
    assert why.deciding[0].action == why.action


def test_wrong_observation_shape_is_a_clear_error(example_wrap) -> None:
    bundle = Bundle.load(example_wrap.bundle)
    with pytest.raises(ValueError, match=r"observation has shape \(3,\); this bundle takes \(4,\)"):
        bundle.act(np.zeros(3))
    with pytest.raises(ValueError, match="explain takes one observation"):
        bundle.explain(np.zeros((2, 4)))


def test_a_modified_model_is_refused(bundle_copy: Path) -> None:
    model = bundle_copy / "model.onnx"
    model.write_bytes(model.read_bytes() + b"\x00")
    with pytest.raises(BundleError, match="different from the sha256 recorded in bundle.json"):
        Bundle.load(bundle_copy)


def test_not_a_bundle(tmp_path: Path) -> None:
    with pytest.raises(BundleError, match="not a pwconvert bundle"):
        Bundle.load(tmp_path)


def test_wrap_records_the_thread_setting_it_measured_and_load_uses_it(example_wrap, bundle_copy: Path) -> None:
    import json

    from pwconvert.pipeline.package import refresh
    from pwconvert.runtime.sessions import choose_threads

    recorded = json.loads((example_wrap.bundle / "bundle.json").read_text())
    runtime, measured = recorded["runtime"], recorded["run"]["batch_1_latency_us"]
    work = recorded["model"]["multiply_adds"]
    assert runtime["intra_op_num_threads"] == choose_threads({1: measured["1 thread"], 0: measured["all threads"]}, work) == 1  # an MLP
    assert runtime["execution_mode"] == "sequential"
    meta = json.loads((bundle_copy / "bundle.json").read_text())
    meta["runtime"]["intra_op_num_threads"] = 2
    refresh(bundle_copy, meta)  # re-hashed, as `evaluate` does: a plain edit would be refused
    assert Bundle.load(bundle_copy).session.get_session_options().intra_op_num_threads == 2
    assert Bundle.load(bundle_copy, threads=1).session.get_session_options().intra_op_num_threads == 1


@pytest.mark.parametrize(
    ("one", "pool", "work", "chosen"),
    [
        (12.0, 30.0, 6_000, 1), (40.0, 20.0, 6_000, 1), (150.0, 100.0, 90_000, 1),  # an MLP keeps one thread, however timed
        (150.0, 100.0, 3_000_000, 0), (150.0, 140.0, 3_000_000, 1), (250.0, 150.0, 14_000_000, 0),  # a CNN: the race decides
        (150.0, 100.0, None, 0), (150.0, 140.0, None, 1),  # work unknown: the race decides
    ],
)
def test_the_pool_is_chosen_only_for_heavy_graphs_it_clearly_speeds_up(one: float, pool: float, work: int | None, chosen: int) -> None:
    from pwconvert.runtime.sessions import choose_threads

    assert choose_threads({1: one, 0: pool}, work) == chosen
