"""Shared test helpers: run the real `imutool` command in a subprocess."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

BROAD_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "datasets" / "broad"


def imutool_command() -> list[str]:
    """The installed `imutool` console script next to this interpreter (else `python -m imutool`)."""
    script = Path(sys.executable).with_name("imutool")
    return [str(script)] if script.exists() else [sys.executable, "-m", "imutool"]


def run_imutool(*args, input=None, check=False, timeout=120, **kwargs) -> subprocess.CompletedProcess:
    """Run `imutool ARGS…` as a user would; returns the CompletedProcess (stdout bytes, stderr text)."""
    env = dict(os.environ, COLUMNS="200")
    proc = subprocess.run(imutool_command() + [str(a) for a in args], input=input, capture_output=True,
                          timeout=timeout, env=env, **kwargs)
    proc.stderr = proc.stderr.decode(errors="replace")
    if check and proc.returncode != 0:
        raise AssertionError(f"imutool {' '.join(map(str, args))} exited {proc.returncode}:\n{proc.stderr}")
    return proc


@pytest.fixture
def imutool():
    return run_imutool


def broad_trials() -> list[Path]:
    """The shared BROAD trial files (empty when the dataset is not beside the checkout)."""
    return sorted(BROAD_DIR.glob("*.hdf5"))


requires_broad = pytest.mark.skipif(not broad_trials(), reason="../shared/datasets/broad not present")
