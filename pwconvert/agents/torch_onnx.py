"""Quiet, single-file torch -> ONNX export at one opset, so graphs from different sources compose.

torch's dynamo exporter prints progress on stdout and warns loudly; pwconvert owns the terminal, so both are
captured and only a failure is reported. TorchScript modules cannot go through torch.export and use the
TorchScript exporter, at the same opset.
"""

from __future__ import annotations

import ast
import contextlib
import io
import logging
import warnings
from collections.abc import Sequence

import onnx
import torch

OPSET = 20
IR_VERSION = 10


@contextlib.contextmanager
def _quiet():
    sink = io.StringIO()
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
            warnings.simplefilter("ignore")
            yield sink
    finally:
        logger.setLevel(level)


_SCOPES = "pkg.torch.onnx.name_scopes"


def _finish(model: onnx.ModelProto) -> onnx.ModelProto:
    """Only the computation: the exporter annotates every node with its source file's absolute path and line, which
    would leak the build machine's paths into a deployed graph and change its bytes with every edit of the code.

    The module each node came from is kept in its name, as the TorchScript exporter writes it
    (`/features/features.0/Gemm`), so that `agent.latent` can name a module whichever exporter ran.
    """
    model.ir_version = IR_VERSION
    del model.metadata_props[:]
    for node in [*model.graph.node, *(n for function in model.functions for n in function.node)]:
        scopes = next((entry.value for entry in node.metadata_props if entry.key == _SCOPES), None)
        if scopes is not None:
            node.name = "/" + "/".join([*_module_scopes(scopes), node.name])
        del node.metadata_props[:]
        node.doc_string = ""
    return model


def _module_scopes(text: str) -> list[str]:
    """`"['', 'features', 'features.0', 'linear']"` -> `['features', 'features.0']` (the last entry is the op's own)."""
    try:
        scopes = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return []
    return [str(s) for s in scopes[1:-1] if s] if isinstance(scopes, list) else []


def export_module(
    module: torch.nn.Module, example: torch.Tensor, input_name: str, output_names: Sequence[str]
) -> onnx.ModelProto:
    """Export `module(example)` with a dynamic batch axis; the graph stays in memory, weights inside it.

    A plain module goes through torch.export (dynamo); if that fails (data-dependent Python code, say) the
    TorchScript tracer is tried before giving up. Raises RuntimeError with both reasons.
    """
    if isinstance(module, torch.jit.ScriptModule):
        return _export_torchscript(module, example, input_name, output_names)
    with _quiet():
        try:
            program = torch.onnx.export(
                module,
                (example,),
                input_names=[input_name],
                output_names=list(output_names),
                dynamic_shapes=({0: torch.export.Dim("batch")},),
                opset_version=OPSET,
                dynamo=True,
                external_data=False,
                optimize=True,
                verify=False,
            )
            return _finish(program.model_proto)
        except Exception as dynamo_error:  # noqa: BLE001 - fall back, then report both
            try:
                return _export_torchscript(module, example, input_name, output_names)
            except Exception as trace_error:  # noqa: BLE001
                raise RuntimeError(f"torch.export failed ({dynamo_error}); tracing failed too ({trace_error})") from trace_error


def _export_torchscript(module: torch.nn.Module, example: torch.Tensor, input_name: str, output_names: Sequence[str]) -> onnx.ModelProto:
    buffer = io.BytesIO()
    with _quiet():
        torch.onnx.export(
            module,
            (example,),
            buffer,
            input_names=[input_name],
            output_names=list(output_names),
            dynamic_axes={input_name: {0: "batch"}, **{name: {0: "batch"} for name in output_names}},
            opset_version=OPSET,
            dynamo=False,
        )
    return _finish(onnx.load_from_string(buffer.getvalue()))
