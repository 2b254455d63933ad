"""Tampered bundles: any flipped byte, removed file or added file makes `validate` fail, naming the file."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import tally

from pwconvert.validate import validate_bundle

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
