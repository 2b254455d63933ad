"""test_vectors.json: the test vectors with a tolerance per output entry, readable without numpy.

test_vectors.npz needs an .npz parser, and its float32-aware tolerance exists only in Python
(pipeline/tolerances.py). The JSON form carries each array as base64 of its little-endian row-major bytes and
the tolerance already worked out per entry, so a client in any language checks a runtime with one comparison:
|got - expected| <= tolerance (+inf: a near tie that is not compared).
"""

from __future__ import annotations

import base64
import json
from typing import Any

import numpy as np

from pwconvert.pipeline.tolerances import output_tolerances
from pwconvert.runtime import OUTPUTS

FORMAT = "pwconvert-test-vectors-1"
RTOL = 1e-4
ATOL = 1e-4
"""The tolerances `pwconvert validate` checks the test vectors with (float32-aware, see pipeline/tolerances.py)."""
DTYPES = {"uint8": np.uint8, "float32": np.float32, "int64": np.int64}


def encode(array: np.ndarray) -> dict[str, Any]:
    array = np.ascontiguousarray(array)
    little = array.astype(array.dtype.newbyteorder("<"), copy=False)
    return {"dtype": array.dtype.name, "shape": list(array.shape), "data": base64.b64encode(little.tobytes()).decode("ascii")}


def decode(entry: dict[str, Any]) -> np.ndarray:
    """One encoded array; a dtype or size that does not fit is refused with ValueError."""
    dtype = DTYPES.get(entry.get("dtype"))
    if dtype is None:
        raise ValueError(f"dtype {entry.get('dtype')!r} is not one of {', '.join(DTYPES)}")
    raw = base64.b64decode(entry["data"], validate=True)
    shape = tuple(int(n) for n in entry["shape"])
    array = np.frombuffer(raw, dtype=np.dtype(dtype).newbyteorder("<"))
    if array.size != int(np.prod(shape)):
        raise ValueError(f"{len(raw)} bytes do not hold a {entry['dtype']} array of shape {list(shape)}")
    return array.reshape(shape).astype(dtype)


def tolerance_inputs(meta: dict[str, Any]) -> tuple[np.ndarray, np.ndarray | None, float]:
    """W' (M, P), the continuous action scale (None for discrete) and the similarity eps, from bundle.json."""
    discrete = meta["action_space"]["type"] == "discrete"
    weights = np.zeros((len(meta["actions"]), len(meta["prototypes"])))
    for j, proto in enumerate(meta["prototypes"]):
        weights[proto["action"], j] = proto["weight"]
    scale = None if discrete else np.asarray(meta["action_map"]["scale"], np.float64)
    return weights, scale, float(meta["model"]["similarity_eps"])


def expected_tolerances(vectors: dict[str, np.ndarray], meta: dict[str, Any]) -> dict[str, np.ndarray]:
    """Per output, the float32 tolerance of each entry of the test vectors (what test_vectors.json records)."""
    weights, scale, eps = tolerance_inputs(meta)
    tolerances = output_tolerances(vectors, weights, scale, vectors["prototypes"], eps, RTOL, ATOL)
    return {name: np.broadcast_to(tolerances[name], vectors[name].shape).astype(np.float32) for name in OUTPUTS}


def vectors_json(vectors: dict[str, np.ndarray], meta: dict[str, Any]) -> str:
    """test_vectors.json's text for the test vectors `vectors` (the .npz's arrays) of the bundle `meta` describes."""
    tolerances = expected_tolerances(vectors, meta)
    document = {
        "format": FORMAT,
        "encoding": "each array: dtype, shape and data, the base64 of its little-endian bytes in row-major (C) order",
        "rule": "an output entry passes when |got - expected| <= tolerance; +inf marks a near tie that is not compared",
        "rtol": RTOL,
        "atol": ATOL,
        "inputs": {"obs": encode(vectors["obs"])},
        "outputs": {name: {"expected": encode(vectors[name]), "tolerance": encode(tolerances[name])} for name in OUTPUTS},
        "prototype_rows": [int(i) for i in vectors["prototype_rows"]],
    }
    return json.dumps(document, indent=1) + "\n"


def read_vectors_json(text: str) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(obs, expected outputs, tolerances) from test_vectors.json's text; ValueError if it is not that file."""
    document = json.loads(text)
    if document.get("format") != FORMAT:
        raise ValueError(f"format is {document.get('format')!r}, expected {FORMAT!r}")
    outputs = document["outputs"]
    missing = [name for name in OUTPUTS if name not in outputs]
    if missing:
        raise ValueError(f"no expected values for {', '.join(missing)}")
    expected = {name: decode(outputs[name]["expected"]) for name in OUTPUTS}
    return decode(document["inputs"]["obs"]), expected, {name: decode(outputs[name]["tolerance"]) for name in OUTPUTS}
