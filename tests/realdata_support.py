"""Where the shared real-world files are (``../shared/realdata``, see its README), and a skip mark for their absence."""

from pathlib import Path

import pytest

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"

requires_realdata = pytest.mark.skipif(not REALDATA.is_dir(), reason="../shared/realdata not present")


def one_line_error(proc, *words) -> str:
    """The single ``imutool: error:`` line of a failed run (asserting exit 1, no traceback, the ``words``)."""
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.startswith("imutool: error:")]
    assert len(lines) == 1 and proc.stderr.strip().splitlines()[-1] == lines[0], proc.stderr
    for word in words:
        assert word in lines[0], lines[0]
    return lines[0]
