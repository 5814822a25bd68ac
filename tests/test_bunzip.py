"""imutool's bzip2 decoder (formats/_bunzip.c, for ROS 1 bag chunks) against Python's bz2 module (libbz2):
equal bytes on every stream libbz2 writes, None (the caller then asks libbz2) on anything else."""

import bz2
import random

import numpy as np
import pytest

from imutool.formats._bunzip import decompress
from realdata_support import REALDATA, requires_realdata


def streams():
    """Inputs that reach every path: runs of every length near the run-length step's 4 + count, all 256
    bytes, a string repeated, incompressible bytes, several blocks, ROS-like records."""
    rng = random.Random(7)
    yield "empty", b"", 9
    yield "one byte", b"x", 9
    for n in (3, 4, 5, 8, 255, 258, 259, 260, 263, 520, 1000):
        yield f"run of {n}", b"a" * n + b"b" + b"a" * (n + 1), 9
    yield "all bytes", bytes(range(256)) * 40, 9
    for period in (b"ab", bytes(range(10)), b"abcab"):      # a block of a repeated string: several cycles
        yield f"{period!r} repeated", period * 4000, 9
    yield "random", rng.randbytes(300_000), 9
    yield "random, level 1 (3 blocks)", rng.randbytes(250_000), 1
    runs = b"".join(bytes([rng.randrange(4)]) * rng.choice([1, 2, 3, 4, 5, 6, 259, 300]) for _ in range(60_000))
    yield "runs, level 1", runs, 1
    record = np.zeros(50, dtype=[("seq", "<u4"), ("stamp", "<u4", 2), ("v", "<f8", 37)])
    record["seq"] = np.arange(50)
    record["v"] = np.random.default_rng(1).normal(size=(50, 37)).round(2)
    yield "ROS-like, 2 blocks", record.tobytes() * 400, 5


@pytest.mark.parametrize("name,data,level", list(streams()), ids=lambda x: x if isinstance(x, str) else "")
def test_equal_to_libbz2(name, data, level):
    packed = bz2.compress(data, level)
    assert decompress(packed, len(data)) == bz2.decompress(packed) == data


def test_concatenated_streams_like_libbz2():
    parts = [b"first " * 1000, b"", bytes(range(256)) * 3]
    packed = b"".join(bz2.compress(part) for part in parts)
    assert decompress(packed, sum(map(len, parts))) == bz2.decompress(packed)


def test_anything_else_is_none_for_the_bz2_module_to_judge():
    data = bytes(range(256)) * 2000
    packed = bz2.compress(data)
    assert decompress(packed, len(data) - 1) is None          # not the size the chunk header says
    assert decompress(packed, len(data) + 1) is None
    assert decompress(packed, 1 << 40) is None                # nothing allocated for a damaged size field
    assert decompress(packed[:len(packed) // 2], len(data)) is None      # cut
    assert decompress(packed + b"junk", len(data)) is None     # bytes after the stream
    assert decompress(b"BZh0" + packed[4:], len(data)) is None
    assert decompress(b"not bzip2 at all", 10) is None
    rng = random.Random(3)
    for _ in range(200):                                        # damaged anywhere: None, never wrong bytes
        damaged = bytearray(packed)
        damaged[rng.randrange(10, len(packed))] ^= 1 << rng.randrange(8)
        assert decompress(bytes(damaged), len(data)) in (None, data)


@requires_realdata
def test_every_chunk_of_the_real_bag_equals_libbz2():
    from imutool.formats.rosbag import _Ros1Bag
    data = (REALDATA / "ros1" / "phidgets_imu_upside_down.bag").read_bytes()
    chunks = [c for c in _Ros1Bag(data, "phidgets").chunks if c.compression == "bz2"]
    assert len(chunks) == 10
    for chunk in chunks:
        raw = data[chunk.start:chunk.start + chunk.length]
        assert decompress(raw, chunk.size) == bz2.decompress(raw)
