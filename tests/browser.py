"""Headless Chromium for the tests of the bundle's pages: the DOM after the scripts ran, and a screenshot."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync"]


def chromium() -> str:
    """The browser, or a skip (a failure where .ci/run sets PWCONVERT_REQUIRE_BROWSER)."""
    found = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    if found is None:
        if os.environ.get("PWCONVERT_REQUIRE_BROWSER"):
            pytest.fail("chromium is required here (PWCONVERT_REQUIRE_BROWSER is set) but was not found")
        pytest.skip("no chromium on this machine (CI installs Debian's; .ci/run sets PWCONVERT_REQUIRE_BROWSER)")
    return found


def dom(page: str, profile: Path) -> str:
    """The page's DOM once its scripts have run."""
    return subprocess.run([chromium(), *FLAGS, f"--user-data-dir={profile}", "--virtual-time-budget=5000", "--dump-dom", page],
                          capture_output=True, text=True, timeout=60, check=True).stdout


def screenshot(page: str, name: str, profile: Path, size: tuple[int, int] = (1200, 1800)) -> np.ndarray:
    """Save a screenshot as $PWCONVERT_TEST_ARTIFACTS/NAME (else in `profile`'s folder) and return it in grey."""
    artifacts = Path(os.environ.get("PWCONVERT_TEST_ARTIFACTS", profile.parent))
    artifacts.mkdir(parents=True, exist_ok=True)
    shot = artifacts / name
    subprocess.run([chromium(), *FLAGS, f"--user-data-dir={profile}", f"--window-size={size[0]},{size[1]}", "--virtual-time-budget=5000",
                    f"--screenshot={shot}", page], capture_output=True, timeout=60, check=True)
    return np.asarray(Image.open(shot).convert("L"))
