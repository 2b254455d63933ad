"""CI: the wheel holds every module of the source tree, and every module imports from a clean install of it.

    python .ci/check_wheel.py dist/pwconvert-*.whl     # run by the wheel's own interpreter, outside the source tree
"""

from __future__ import annotations

import importlib
import pkgutil
import sys
import zipfile
from pathlib import Path

SOURCE = Path(__file__).resolve().parent.parent / "pwconvert"


def main(wheel: str) -> None:
    in_wheel = {n for n in zipfile.ZipFile(wheel).namelist() if n.startswith("pwconvert/")}
    in_source = {p.relative_to(SOURCE.parent).as_posix() for p in SOURCE.rglob("*.py")}
    in_source |= {f"pwconvert/schemas/{p.name}" for p in (SOURCE / "schemas").glob("*.json")}
    missing = sorted(in_source - in_wheel)
    if missing:
        sys.exit(f"the wheel lacks {len(missing)} file(s) of the source tree: {', '.join(missing)}")
    import pwconvert

    if Path(pwconvert.__file__).resolve().is_relative_to(SOURCE):
        sys.exit(f"pwconvert was imported from the source tree ({pwconvert.__file__}), not from the installed wheel")
    names = [m.name for m in pkgutil.walk_packages(pwconvert.__path__, "pwconvert.")]
    expected = {".".join(Path(f).with_suffix("").parts).removesuffix(".__init__") for f in in_source if f.endswith(".py")} - {"pwconvert"}
    if sorted(expected - set(names)):
        sys.exit(f"modules not found as part of the installed package (a folder without __init__.py?): {', '.join(sorted(expected - set(names)))}")
    for name in names:
        importlib.import_module(name)
    print(f"wheel ok: {len(in_source)} source files present, {len(names)} modules import from {Path(pwconvert.__file__).parent}")


if __name__ == "__main__":
    main(sys.argv[1])
