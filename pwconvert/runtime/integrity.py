"""The bundle's files and their hashes: what `Bundle.load` and `pwconvert validate` check, and `wrap` records."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from pwconvert.errors import BundleError
from pwconvert.runtime.canonical import canonical

BUNDLE_JSON = "bundle.json"
MODEL = "model.onnx"
WEIGHTS = "weights.safetensors"
TEST_VECTORS = "test_vectors.npz"
TEST_VECTORS_JSON = "test_vectors.json"
MODEL_CARD = "README.md"
REPORT = "report.html"
VIEWER = "viewer.html"
REPLAY = "replay.mp4"
RESULTS = "results.json"
SHEET = "sheet.png"


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def read_meta(path: Path) -> dict[str, Any]:
    """bundle.json of the bundle directory `path`, parsed but not validated.

    A path that is not a bundle is refused with the one it most likely meant: the parent directory that `wrap -o`
    was given (it holds NAME.pwnet/), or a file inside a bundle.
    """
    path = Path(path)
    meta_path = path / BUNDLE_JSON
    if not meta_path.is_file():
        wrote = "Pass the NAME.pwnet directory that `pwconvert wrap` wrote."
        if not path.exists():
            raise BundleError(f"{path}: no such bundle directory. {wrote}")
        if path.is_file():
            if (path.parent / BUNDLE_JSON).is_file():
                raise BundleError(f"{path}: a file inside a bundle, not a bundle: did you mean {path.parent}? Pass the NAME.pwnet directory itself.")
            raise BundleError(f"{path}: a file, not a bundle directory. {wrote}")
        try:
            inside = sorted(p for p in path.iterdir() if not p.name.startswith(".") and (p / BUNDLE_JSON).is_file())
        except OSError:
            inside = []
        if inside:
            meant = " or ".join(str(p) for p in inside[:3]) + (f" (or one of {len(inside) - 3} more)" if len(inside) > 3 else "")
            held = "a bundle" if len(inside) == 1 else f"{len(inside)} bundles"
            raise BundleError(
                f"{path}: not a pwconvert bundle but a directory holding {held} (it has no bundle.json; `pwconvert wrap -o {path}` "
                f"writes {path / 'NAME.pwnet'}): did you mean {meant}?"
            )
        raise BundleError(f"{path}: not a pwconvert bundle (no bundle.json). {wrote}")
    try:
        return json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BundleError(f"{meta_path}: not valid JSON ({exc}); the bundle is corrupted. Re-run `pwconvert wrap`.") from exc


def file_hashes(root: Path) -> dict[str, str]:
    """sha256 of every file under `root` except bundle.json, keyed by POSIX relative path."""
    return {
        p.relative_to(root).as_posix(): sha256_file(p)
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.relative_to(root).as_posix() != BUNDLE_JSON
    }


def meta_text(meta: dict[str, Any]) -> str:
    """bundle.json exactly as pwconvert writes it; `validate` requires the file to be this text of its own content,
    so that an edit anywhere in it, even one that leaves the JSON meaning the same, is caught."""
    return json.dumps(meta, indent=2) + "\n"


HASH_SCHEME = "sha256-rfc8785"
"""sha256 of the UTF-8 bytes of RFC 8785 canonical JSON (runtime.canonical): any language's JSON parser and a JCS
serialiser give the same text, so a client recomputes the hashes from the parsed bundle.json."""


def integrity(meta: dict[str, Any]) -> dict[str, str]:
    """sha256 of bundle.json's content without `integrity` and `run`, and of `run` alone (HASH_SCHEME).

    `run` (creation time, timings) is what differs between two wraps of the same inputs; hashing it apart keeps
    content_sha256 identical across such wraps while an edit to either part is still detected.
    """
    content = {k: v for k, v in meta.items() if k not in ("integrity", "run")}
    digest = lambda value: hashlib.sha256(canonical(value).encode()).hexdigest()  # noqa: E731
    return {"scheme": HASH_SCHEME, "content_sha256": digest(content), "run_sha256": digest(meta.get("run"))}


def verify_bundle(path: Path, meta: dict[str, Any]) -> None:
    """Refuse a bundle that is not exactly what `wrap` wrote: bundle.json edited (even to the same JSON meaning),
    or a file missing or different from the sha256 it records. It detects edits and corruption, not a forger who
    also recomputes the hashes."""
    meta_path = path / BUNDLE_JSON
    recorded = meta.get("integrity")
    if meta_path.read_text() != meta_text(meta) or recorded != integrity(meta):
        raise BundleError(
            f"{meta_path}: edited since `pwconvert wrap` wrote it (its content no longer matches integrity.content_sha256); "
            "the prototype names, W', thresholds or file paths it gives cannot be trusted. Restore the bundle or re-run `pwconvert wrap`."
        )
    files = meta.get("files") or {}
    if MODEL not in files:
        raise BundleError(f"{meta_path}: records no hash for {MODEL}; not a complete bundle. Re-run `pwconvert wrap`.")
    for name, expected in files.items():
        file = path / name
        if not file.is_file() or sha256_file(file) != expected:
            raise BundleError(
                f"{file}: missing or different from the sha256 recorded in bundle.json; the bundle was modified or "
                "corrupted. Run `pwconvert validate` on it, or re-run `pwconvert wrap`."
            )
