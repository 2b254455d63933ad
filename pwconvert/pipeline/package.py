"""Write a `NAME.pwnet/` bundle atomically: staged, hashed (runtime.integrity), checked, then swapped into place.

Everything is written into a hidden temporary directory beside the target, hashed, checked by the caller
(`pwconvert wrap` runs the full validation there), and only then renamed into place: a failure at any
point leaves no partial bundle, and an existing bundle is replaced only by a complete, validated one.
"""

from __future__ import annotations

import ctypes
import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from PIL import Image
from safetensors.numpy import save_file

from pwconvert.errors import BundleError
from pwconvert.pipeline.leftovers import interrupts_held, remove_leftovers
from pwconvert.runtime.integrity import BUNDLE_JSON, MODEL, MODEL_CARD, REPORT, RESULTS, SHEET, TEST_VECTORS, WEIGHTS, file_hashes, integrity, meta_text
from pwconvert.schema_validation import schema_errors


def slug(text: str) -> str:
    """A file-name-safe version of a prototype name."""
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:40] or "prototype"


@dataclass
class BundleContents:
    """Everything that goes into a bundle; `meta` is bundle.json without its `files` hashes."""

    name: str
    meta: dict[str, Any]
    model: onnx.ModelProto
    weights: dict[str, np.ndarray]
    weights_metadata: dict[str, str]
    test_vectors: dict[str, np.ndarray]
    images: dict[str, Image.Image] = field(default_factory=dict)
    """Relative path -> image (prototype pictures, the prototype sheet)."""
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    """Relative path -> array saved as .npy (prototype states)."""
    documents: dict[str, Callable[[dict[str, Any]], str]] = field(default_factory=dict)
    """Relative path -> renders the text file (model card, report, viewer) from the final bundle.json content."""
    files: dict[str, bytes] = field(default_factory=dict)
    """Relative path -> bytes written as they are (the replay movie)."""


def check_output(out_dir: Path, name: str, force: bool) -> Path:
    """The bundle's final path, if it may be written: nothing there, or a bundle and `force`. Run before any work."""
    final = Path(out_dir) / f"{name}.pwnet"
    if final.exists() and not (final / BUNDLE_JSON).is_file():
        raise BundleError(f"{final} exists and is not a pwconvert bundle; pwconvert will not replace it. Remove it or choose another -o.")
    if final.exists() and not force:
        raise BundleError(f"{final} already exists. Pass --force to replace it (only once the new bundle is complete and validated), or choose another -o.")
    return final


def remove_stale_staging(out_dir: Path, name: str) -> list[Path]:
    """Delete staging directories of `name` left by wraps that were killed (their process is gone); return them."""
    return remove_leftovers(Path(out_dir), f".{name}.pwnet.")


def write_bundle(out_dir: Path, contents: BundleContents, check: Callable[[Path], None] | None = None, force: bool = False) -> Path:
    """Write, hash, check, then move into `out_dir/NAME.pwnet`; returns the final path.

    The staging directory's name carries this process's id, so a later wrap can tell a killed wrap's leftovers
    from a running one's.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    final = check_output(out_dir, contents.name, force)
    remove_stale_staging(out_dir, contents.name)
    staging = None
    try:
        with interrupts_held():  # an interrupt is raised after `staging` is set, so the handler below removes it
            staging = Path(tempfile.mkdtemp(prefix=f".{contents.name}.pwnet.{os.getpid()}.", dir=out_dir))
        onnx.save_model(contents.model, str(staging / MODEL), save_as_external_data=False)
        # one metadata entry: safetensors keeps metadata in a hash map whose order changes from call to call, and two
        # wraps of the same inputs must give the same bytes
        metadata = {"pwconvert": json.dumps(contents.weights_metadata, sort_keys=True)}
        save_file({k: np.ascontiguousarray(v) for k, v in contents.weights.items()}, str(staging / WEIGHTS), metadata=metadata)
        np.savez(staging / TEST_VECTORS, **contents.test_vectors)
        for rel, image in contents.images.items():
            (staging / rel).parent.mkdir(parents=True, exist_ok=True)
            image.save(staging / rel, format="PNG")
        for rel, array in contents.arrays.items():
            (staging / rel).parent.mkdir(parents=True, exist_ok=True)
            np.save(staging / rel, array, allow_pickle=False)
        for rel, data in contents.files.items():
            (staging / rel).write_bytes(data)
        meta = dict(contents.meta)
        for rel, render in contents.documents.items():
            (staging / rel).write_text(render(meta))
        meta["files"] = file_hashes(staging)
        meta["integrity"] = integrity(meta)
        problems = schema_errors(meta, "bundle")
        if problems:
            raise BundleError("internal error: the bundle pwconvert built does not match schemas/bundle.schema.json: " + "; ".join(problems))
        (staging / BUNDLE_JSON).write_text(meta_text(meta))
        _normalise_permissions(staging)
        if check is not None:
            check(staging)
        _swap_into_place(staging, final)
    except BaseException:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
        raise
    return final


def refresh(path: Path, meta: dict[str, Any]) -> None:
    """Replace a bundle's bundle.json with `meta`, re-render its model card, results.json and report, and re-hash every file (the
    viewer and the replay show the recorded episode, not the metrics, and stay as they are).

    Used to record new metrics (pwconvert evaluate). Each file is written beside its target and renamed over it,
    so a reader sees the old file or the new one, never half of one.
    """
    from pwconvert.explain.card import render_model_card, render_results
    from pwconvert.explain.report import render_report

    meta = dict(meta)
    meta.pop("files", None)
    meta.pop("integrity", None)
    images = {rel: Image.open(path / rel) for rel in [*(p["image"] for p in meta["prototypes"]), SHEET]}
    for rel, text in ((MODEL_CARD, render_model_card(meta)), (RESULTS, render_results(meta)), (REPORT, render_report(meta, images, SHEET))):
        _replace(path / rel, text)
    meta["files"] = file_hashes(path)
    meta["integrity"] = integrity(meta)
    problems = schema_errors(meta, "bundle")
    if problems:
        raise BundleError(f"internal error: the refreshed bundle.json does not match schemas/bundle.schema.json: {'; '.join(problems)}")
    _replace(path / BUNDLE_JSON, meta_text(meta))


def _replace(target: Path, text: str) -> None:
    staging = target.with_name(f".{target.name}.new")
    staging.write_text(text)
    os.chmod(staging, target.stat().st_mode & 0o777 if target.exists() else 0o644)
    os.replace(staging, target)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2 with RENAME_EXCHANGE): at no instant is `b` missing."""
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    return renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0


def _normalise_permissions(root: Path) -> None:
    """mkdtemp makes a private directory; a bundle is ordinary output, readable as the umask allows."""
    umask = os.umask(0)
    os.umask(umask)
    for path in [root, *root.rglob("*")]:
        os.chmod(path, (0o777 if path.is_dir() else 0o666) & ~umask)


def _swap_into_place(staging: Path, final: Path) -> None:
    """Rename the finished bundle into place; an old bundle there is swapped out in one step where Linux allows."""
    if not final.exists():
        staging.rename(final)
        return
    if _exchange(staging, final):
        shutil.rmtree(staging, ignore_errors=True)  # the old bundle, now under the staging name
        return
    retired = Path(tempfile.mkdtemp(prefix=f".{final.name}.old.", dir=final.parent))
    retired.rmdir()
    final.rename(retired)
    staging.rename(final)
    shutil.rmtree(retired, ignore_errors=True)
