from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from onnx import TensorProto, helper
from PIL import Image

from pwconvert.errors import BundleError
from pwconvert.pipeline.package import BundleContents, slug, write_bundle
from pwconvert.runtime.integrity import file_hashes, sha256_file


class Boom(RuntimeError):
    pass


def _contents(example_meta: dict) -> BundleContents:
    graph = helper.make_graph(
        [helper.make_node("Identity", ["obs"], ["y"])], "g",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", 4])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["batch", 4])],
    )
    meta = {k: v for k, v in example_meta.items() if k != "files"}
    return BundleContents(
        name="demo",
        meta=meta,
        model=helper.make_model(graph),
        weights={"w": np.ones((2, 3), np.float32)},
        weights_metadata={"format": "test"},
        test_vectors={"obs": np.zeros((1, 4), np.float32)},
        images={**{p["image"]: Image.new("RGB", (4, 4)) for p in meta["prototypes"]}, "sheet.png": Image.new("RGB", (8, 8))},
        arrays={p["state"]: np.zeros(4, np.float32) for p in meta["prototypes"]},
        documents={"README.md": lambda m: f"# {m['name']}\n", "report.html": lambda m: "<html></html>", "viewer.html": lambda m: "<html></html>",
                   "results.json": lambda m: "{}\n"},
        files={"replay.mp4": b"\x00\x00\x00\x18ftypisom"},
    )


@pytest.fixture
def example_meta(example_wrap) -> dict:
    return json.loads((example_wrap.bundle / "bundle.json").read_text())


def test_writes_every_file_with_its_hash(tmp_path: Path, example_meta: dict) -> None:
    final = write_bundle(tmp_path, _contents(example_meta))
    assert final == tmp_path / "demo.pwnet"
    meta = json.loads((final / "bundle.json").read_text())
    assert meta["files"] == file_hashes(final)
    assert set(meta["files"]) == {"model.onnx", "weights.safetensors", "test_vectors.npz", "README.md", "report.html", "sheet.png",
                                  "viewer.html", "results.json", "replay.mp4",
                                  *(p["image"] for p in meta["prototypes"]), *(p["state"] for p in meta["prototypes"])}
    assert meta["files"]["model.onnx"] == sha256_file(final / "model.onnx")
    assert (final / "replay.mp4").read_bytes() == b"\x00\x00\x00\x18ftypisom"  # binary files as given
    assert [p.name for p in tmp_path.iterdir()] == ["demo.pwnet"]  # no staging directory left behind
    assert (final.stat().st_mode & 0o777) != 0o700  # not mkdtemp's private mode


def test_a_failing_check_leaves_nothing(tmp_path: Path, example_meta: dict) -> None:
    def check(staging: Path) -> None:
        assert (staging / "bundle.json").is_file()  # the check sees the complete bundle
        raise Boom("validation failed")

    with pytest.raises(Boom):
        write_bundle(tmp_path, _contents(example_meta), check=check)
    assert list(tmp_path.iterdir()) == []


def test_a_failure_keeps_the_previous_bundle(tmp_path: Path, example_meta: dict) -> None:
    first = write_bundle(tmp_path, _contents(example_meta))
    before = (first / "bundle.json").read_text()

    def check(staging: Path) -> None:
        raise Boom("no")

    with pytest.raises(Boom):
        write_bundle(tmp_path, _contents(example_meta), check=check, force=True)
    assert (first / "bundle.json").read_text() == before
    assert [p.name for p in tmp_path.iterdir()] == ["demo.pwnet"]


def test_replaces_a_previous_bundle_only_with_force(tmp_path: Path, example_meta: dict) -> None:
    write_bundle(tmp_path, _contents(example_meta))
    (tmp_path / "demo.pwnet" / "stale.txt").write_text("old")
    with pytest.raises(BundleError, match="already exists. Pass --force"):
        write_bundle(tmp_path, _contents(example_meta))
    assert (tmp_path / "demo.pwnet" / "stale.txt").is_file()
    final = write_bundle(tmp_path, _contents(example_meta), force=True)
    assert not (final / "stale.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demo.pwnet"]


def test_refuses_to_replace_a_directory_that_is_not_a_bundle(tmp_path: Path, example_meta: dict) -> None:
    (tmp_path / "demo.pwnet").mkdir()
    (tmp_path / "demo.pwnet" / "precious.txt").write_text("user data")
    with pytest.raises(BundleError, match="exists and is not a pwconvert bundle"):
        write_bundle(tmp_path, _contents(example_meta))
    assert (tmp_path / "demo.pwnet" / "precious.txt").read_text() == "user data"


def test_meta_that_breaks_the_schema_is_not_written(tmp_path: Path, example_meta: dict) -> None:
    contents = _contents(example_meta)
    contents.meta["prototypes"][0]["image"] = "../escape.png"
    contents.images = {"prototypes/x.png": Image.new("RGB", (2, 2))}
    with pytest.raises(BundleError, match="does not match schemas/bundle.schema.json"):
        write_bundle(tmp_path, contents)
    assert list(tmp_path.iterdir()) == []


def test_slug() -> None:
    assert slug("Pole falling LEFT!") == "pole-falling-left"
    assert slug("***") == "prototype"
