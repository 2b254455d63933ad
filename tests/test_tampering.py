"""Tampered bundles: any flipped byte, removed file or added file makes `validate` fail, naming the file; an
edited bundle.json or a changed file is refused by the runtime's `Bundle.load`."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import tally

from pwconvert.errors import BundleError
from pwconvert.pipeline.validate import validate_bundle
from pwconvert.runtime import Bundle

POSITIONS_PER_FILE = 32
"""Byte positions tried in each file: the first, the last, and evenly spread ones between."""


def _named_in_failures(path: Path, name: str) -> bool:
    report = validate_bundle(path)
    return not report.passed and any(name in check.measured for check in report.failures())


def test_every_single_byte_flip_is_detected(bundle_copy: Path) -> None:
    files = sorted(p for p in bundle_copy.rglob("*") if p.is_file())
    assert len(files) >= 10  # model, weights, bundle.json, test vectors, card, report, sheet, prototype pictures and states
    undetected = []
    for file in files:
        name = file.relative_to(bundle_copy).as_posix()
        original = file.read_bytes()
        for position in np.unique(np.linspace(0, len(original) - 1, POSITIONS_PER_FILE).astype(int)):
            flipped = bytearray(original)
            flipped[position] ^= 0xFF
            file.write_bytes(bytes(flipped))
            tally.tried("tamperings")
            if not _named_in_failures(bundle_copy, name):
                undetected.append((name, int(position)))
                tally.failed("tamperings")
        file.write_bytes(original)
    assert not undetected, undetected
    assert validate_bundle(bundle_copy).passed  # and the restored bundle is whole again


def test_a_removed_or_an_added_file_is_detected(bundle_copy: Path, tmp_path: Path) -> None:
    undetected = []
    for file in sorted(p for p in bundle_copy.rglob("*") if p.is_file()):
        name = file.relative_to(bundle_copy).as_posix()
        kept = tmp_path / "kept"
        shutil.copy2(file, kept)
        file.unlink()
        tally.tried("tamperings")
        if not _named_in_failures(bundle_copy, name):
            undetected.append(name)
            tally.failed("tamperings")
        shutil.copy2(kept, file)
    for extra in ("extra.onnx", "prototypes/extra.png", ".hidden"):
        (bundle_copy / extra).write_bytes(b"payload")
        tally.tried("tamperings")
        if not _named_in_failures(bundle_copy, extra):
            undetected.append(extra)
            tally.failed("tamperings")
        (bundle_copy / extra).unlink()
    assert not undetected, undetected


def _edited(meta: dict, edit: str) -> dict:
    meta = json.loads(json.dumps(meta))
    if edit == "prototype name":
        meta["prototypes"][0]["name"] = "something else"
    elif edit == "W'":
        meta["prototypes"][0]["weight"] = -meta["prototypes"][0]["weight"]
    elif edit == "familiarity threshold":
        meta["familiarity"]["threshold"] = -1.0
    elif edit == "image path":
        meta["prototypes"][0]["image"], meta["prototypes"][1]["image"] = meta["prototypes"][1]["image"], meta["prototypes"][0]["image"]
    return meta


@pytest.mark.parametrize("edit", ["prototype name", "W'", "familiarity threshold", "image path", "reformatted only"])
def test_runtime_refuses_an_edited_bundle_json(bundle_copy: Path, edit: str) -> None:
    meta_path = bundle_copy / "bundle.json"
    meta = json.loads(meta_path.read_text())
    Bundle.load(bundle_copy)  # the bundle as written loads
    text = json.dumps(meta) if edit == "reformatted only" else json.dumps(_edited(meta, edit), indent=2) + "\n"
    meta_path.write_text(text)
    with pytest.raises(BundleError, match=r"bundle\.json: edited since `pwconvert wrap` wrote it"):
        Bundle.load(bundle_copy)
    assert Bundle.load(bundle_copy, verify=False).meta == (meta if edit == "reformatted only" else _edited(meta, edit))


def test_runtime_refuses_a_changed_prototype_picture(bundle_copy: Path) -> None:
    picture = bundle_copy / json.loads((bundle_copy / "bundle.json").read_text())["prototypes"][0]["image"]
    picture.write_bytes(picture.read_bytes() + b"\0")
    with pytest.raises(BundleError, match=picture.name):
        Bundle.load(bundle_copy)
