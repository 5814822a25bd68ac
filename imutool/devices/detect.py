"""``--protocol auto``: tell WitMotion packets, MotionCal lines and generic text lines apart from the first bytes."""

from __future__ import annotations

import re

from imutool.devices.witmotion import HEADER, KNOWN_TYPES, SIZE, checksum

PROTOCOLS = ("csv", "motioncal", "witmotion")
#: Evidence needed: this many checksummed packets in a row, or this many complete lines of one kind.
PACKETS_NEEDED = 3
LINES_NEEDED = 2
_NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")
_SPLIT = re.compile(r"[,;\t ]+|\s*[:=]\s*")


def detect(data: bytes) -> tuple[str | None, str]:
    """``(protocol, reason)`` from the bytes received so far; protocol None = not sure yet."""
    if _witmotion_run(data) >= PACKETS_NEEDED:
        return "witmotion", f"{PACKETS_NEEDED} checksummed 0x55 packets in a row"
    lines = [line.strip() for line in re.split(rb"[\r\n]+", data)[1:-1]]   # drop the partial ends
    kinds = [kind for kind in map(_line_kind, lines) if kind]
    for protocol, why in (("motioncal", "lines starting with Raw: or Uni:"),
                          ("csv", "text lines of 6 or more numbers")):
        if kinds.count(protocol) >= LINES_NEEDED:
            return protocol, why
    return None, describe(data)


def describe(data: bytes) -> str:
    """Why ``data`` is not (yet) recognisable, for the error message."""
    if not data:
        return "no bytes received"
    printable = sum(32 <= b < 127 or b in (9, 10, 13) for b in data) / len(data)
    if printable < 0.9 and _witmotion_run(data) == 0:
        return (f"{len(data)} bytes that are neither text lines nor WitMotion packets "
                "(wrong --baud?)")
    return f"{len(data)} bytes without lines of numbers, Raw:/Uni: lines or WitMotion packets"


def _witmotion_run(data: bytes) -> int:
    """The longest run of consecutive valid WitMotion packets in ``data``."""
    best = 0
    start = data.find(HEADER)
    while 0 <= start <= len(data) - SIZE:
        run, i = 0, start
        while i + SIZE <= len(data) and data[i] == HEADER and data[i + 1] in KNOWN_TYPES \
                and checksum(data[i:i + SIZE]) == data[i + 10]:
            run += 1
            i += SIZE
        best = max(best, run)
        if best >= PACKETS_NEEDED:
            break
        start = data.find(HEADER, start + 1)
    return best


def _line_kind(line: bytes) -> str | None:
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError:
        return None
    if text.startswith(("Raw:", "Uni:")):
        return "motioncal"
    tokens = [t for t in _SPLIT.split(text) if t]
    numbers = sum(bool(_NUMBER.match(t)) for t in tokens)
    return "csv" if numbers >= 6 else None
