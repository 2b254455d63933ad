"""CI: `pwconvert-runtime`, installed alone in a clean environment, runs a bundle and brings nothing of the converter.

    python .ci/check_runtime_wheel.py BUNDLE     # run by that environment's interpreter, outside the source tree
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

SOURCE = Path(__file__).resolve().parent.parent / "pwconvert"
CONVERTER_ONLY = ("torch", "gymnasium", "sklearn", "onnx", "onnxscript", "safetensors", "PIL", "yaml", "typer", "jsonschema", "av")
"""The full tool's requirements beyond numpy and onnxruntime: none may be installed, let alone imported."""


def main(bundle_path: str) -> None:
    present = [name for name in CONVERTER_ONLY if importlib.util.find_spec(name) is not None]
    if present:
        sys.exit(f"not a runtime-only environment: {', '.join(present)} can be imported")
    import numpy as np

    import pwconvert
    from pwconvert.runtime import Bundle

    if Path(pwconvert.__file__).resolve().is_relative_to(SOURCE):
        sys.exit(f"pwconvert was imported from the source tree ({pwconvert.__file__}), not from the installed wheel")
    bundle = Bundle.load(bundle_path)
    for proto in bundle.prototypes:
        why = bundle.explain(np.load(proto.state))
        if why.most_similar.name != proto.name or why.unfamiliar:
            sys.exit(f"at prototype '{proto.name}''s own state the runtime names '{why.most_similar.name}' (unfamiliar: {why.unfamiliar})")
    try:
        pwconvert.wrap  # noqa: B018 - the converter's names must fail with a message that says what to install
    except ModuleNotFoundError as exc:
        if "pip install pwconvert" not in str(exc):
            sys.exit(f"pwconvert.wrap fails without saying what to install: {exc}")
    else:
        sys.exit("pwconvert.wrap imported in a runtime-only environment")
    print(f"runtime wheel ok: pwconvert {pwconvert.__version__} from {Path(pwconvert.__file__).parent}, "
          f"{len(bundle.prototypes)} prototypes explained at their own states, modules: {', '.join(sorted({m.split('.')[0] for m in sys.modules} & {'numpy', 'onnxruntime'}))}")


if __name__ == "__main__":
    main(sys.argv[1])
