"""Shared fixtures: the repository root (tests run from anywhere) and the
`calc` binary the package is compared with (CALC_BIN, else
target/release/calc, which .ci/run builds)."""

import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
REFERENCE = ROOT / "models" / "space_stable_18pos.cal"


def calc_bin() -> Path:
    p = Path(os.environ.get("CALC_BIN", ROOT / "target" / "release" / "calc"))
    if not p.exists():
        raise RuntimeError(f"the calc binary is needed to compare with: build it (cargo build --release) or set CALC_BIN ({p})")
    return p


def cli(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    """Runs the calc command line from the repository root."""
    r = subprocess.run([str(calc_bin()), *args], cwd=ROOT, capture_output=True, text=True, timeout=600)
    if check and r.returncode != 0:
        raise AssertionError(f"calc {' '.join(args)} exited {r.returncode}: {r.stderr}")
    return r


@pytest.fixture(scope="session")
def reference():
    import calc

    return calc.load(REFERENCE)
