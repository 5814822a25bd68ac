"""Shared check of the hostile-input tests: a command failed with one clean error line."""


def assert_one_line_error(proc, *fragments):
    """``proc`` (from run_imutool) exited 1 with exactly one ``imutool: error:`` line holding ``fragments``."""
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("imutool: error: "), proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
