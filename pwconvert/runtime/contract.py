"""What any client needs to feed model.onnx and to know it can run it, written into bundle.json by `wrap`.

The input contract (layout, dtype, range, finiteness) is what the Python runtime enforces in `Bundle.batch`,
stated so that a client in another language refuses the same inputs. The minimum runtime follows from the
graph's IR version and opset: an older onnxruntime refuses the file outright.
"""

from __future__ import annotations

from typing import Any

from pwconvert.errors import BundleError
from pwconvert.spaces import ObservationSpace

ONNXRUNTIME_SUPPORT = ((1, 18, 21, 10), (1, 17, 20, 9), (1, 15, 19, 9), (1, 14, 18, 8), (1, 11, 16, 8))
"""(onnxruntime major, minor, highest ONNX opset, highest IR version), newest first: onnxruntime's version matrix
for the releases pwconvert's graphs can need (its graphs are opset 20, IR 10, which 1.18 was first to read)."""

UINT8_RANGE = (0, 255)


def minimum_onnxruntime(ir_version: int, opset: int) -> str:
    """The oldest onnxruntime that reads a graph of this IR version and default-domain opset."""
    fits = [(major, minor) for major, minor, top_opset, top_ir in ONNXRUNTIME_SUPPORT if opset <= top_opset and ir_version <= top_ir]
    if not fits:
        raise ValueError(f"no known onnxruntime release reads IR version {ir_version} at opset {opset}; extend ONNXRUNTIME_SUPPORT")
    major, minor = min(fits)
    return f"{major}.{minor}"


def runtime_requirements(ir_version: int, opset: int, tested_with: str) -> dict[str, Any]:
    """bundle.json's `model.requires`: what a client's ONNX runtime must support."""
    return {"onnx_ir_version": ir_version, "opset": opset, "onnxruntime": minimum_onnxruntime(ir_version, opset), "tested_with_onnxruntime": tested_with}


def input_contract(observation: ObservationSpace) -> dict[str, Any]:
    """bundle.json's `model.input`: the one tensor the graph takes and which values a runtime refuses."""
    uint8 = observation.dtype == "uint8"
    bounds = observation.to_json()
    return {
        "name": "obs",
        "dtype": "uint8" if uint8 else "float32",
        "shape": ["batch", *observation.shape],
        "layout": "row-major (C order), batch first; one observation may be given without the batch axis",
        "finite": True,
        "range": {"low": UINT8_RANGE[0], "high": UINT8_RANGE[1], "enforced": True} if uint8 else {"low": bounds["low"], "high": bounds["high"], "enforced": False},
    }


def _version(text: str) -> tuple[int, ...]:
    return tuple(int(part) for part in text.split("+")[0].split(".")[:2] if part.isdigit())


def check_onnxruntime(meta: dict[str, Any], installed: str) -> None:
    """Refuse to open a bundle with an onnxruntime older than the one its bundle.json says the graph needs."""
    required = ((meta.get("model") or {}).get("requires") or {}).get("onnxruntime")
    if required and _version(installed) < _version(required):
        raise BundleError(f"bundle.json: model.requires.onnxruntime is {required}, but onnxruntime {installed} is installed. "
                          f"Upgrade it: pip install 'onnxruntime>={required}'.")
