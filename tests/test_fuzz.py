"""Property-based fuzzing (hypothesis) of every reader, the calibration loader and the serial parsers.

The property: a clean :class:`ImutoolError` with a one-line message, or a valid result; never another
exception. Bounded for CI (~30 s in all, derandomised so a run is reproducible); set
``IMUTOOL_FUZZ_EXAMPLES=2000 IMUTOOL_FUZZ_RANDOM=1`` to explore further, and see benchmarks/fuzz.py
for long structure-aware runs.
"""

import os
import struct
import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import imutool
from imutool.calibration.model import Calibration, load_calibration
from imutool.devices.motioncal import MotionCalParser
from imutool.devices.text import TextParser
from imutool.devices.witmotion import WitMotionParser
from imutool.errors import ImutoolError
from imutool.formats import mcap
from imutool.recording import Recording

from realdata_support import REALDATA, requires_realdata

pytestmark = pytest.mark.filterwarnings("ignore")    # readers warn about the damage; that is allowed

SAMPLES = Path(__file__).resolve().parents[1] / "sample_data"
EXAMPLES = int(os.environ.get("IMUTOOL_FUZZ_EXAMPLES", "120"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=not os.environ.get("IMUTOOL_FUZZ_RANDOM"),
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large], database=None)

CSV_SEED = b"".join((SAMPLES / "static.csv").read_bytes().splitlines(keepends=True)[:40])
YAML_SEED = (SAMPLES / "figure8-calibration.yaml").read_text()
MCAP_MAGIC = b"\x89MCAP0\r\n"


def _mcap_seed() -> bytes:
    """One second of sample_data/mag-dance.mcap written by imutool: a few chunks, indexes, statistics."""
    rec = imutool.load(SAMPLES / "mag-dance.mcap").slice(None, 1.0)
    with tempfile.TemporaryDirectory() as directory:
        path = Path(directory, "seed.mcap")
        mcap.write(rec, path)
        return path.read_bytes()


MCAP_SEED = _mcap_seed()

NUMBERS = st.sampled_from(["0", "-0", "1e308", "1e309", "-1e309", "1e-320", "nan", "inf", "-inf", "1e165", "9" * 200,
                           "", "x", "1e", "+", "0x1f", "٣", "32768", "1" + "0" * 400])
BYTES = st.sampled_from([b"\x00", b"\xff", b"\r", b"\n", b"\r\n", b",", b"\"", b"#", b"\xef\xbb\xbf", b"\t",
                         struct.pack("<d", float("nan")), struct.pack("<d", 1e308), b"\xff" * 8, b"\x00" * 8])


@st.composite
def mutated(draw, seed: bytes, max_steps: int = 3):
    """``seed`` after a few byte mutations (flip, overwrite, delete, duplicate, insert, truncate)."""
    data = bytearray(seed)
    for _ in range(draw(st.integers(1, max_steps))):
        if not data:
            data += draw(st.binary(max_size=16))
            continue
        i = draw(st.integers(0, len(data) - 1))
        j = min(len(data), i + draw(st.sampled_from([1, 4, 8, 64, 512])))
        op = draw(st.integers(0, 5))
        if op == 0:
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == 1:
            value = draw(BYTES)
            data[i:i + len(value)] = value
        elif op == 2:
            del data[i:j]
        elif op == 3:
            data[j:j] = data[i:j]
        elif op == 4:
            data[i:i] = draw(st.binary(min_size=1, max_size=32))
        else:
            del data[i:]
    return bytes(data)


@st.composite
def csv_rows_mutated(draw):
    """The CSV seed with fields replaced by odd numbers, rows dropped or duplicated, separators changed."""
    lines = CSV_SEED.split(b"\n")
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(lines) - 1))
        op = draw(st.integers(0, 3))
        if op == 0:
            fields = lines[i].split(b",")
            fields[draw(st.integers(0, len(fields) - 1))] = draw(NUMBERS).encode()
            lines[i] = b",".join(fields)
        elif op == 1:
            del lines[i]
        elif op == 2:
            lines.insert(i, lines[draw(st.integers(0, len(lines) - 1))])
        else:
            lines[i] = lines[i].replace(b",", draw(st.sampled_from([b";", b"\t", b" ", b",,", b"\r"])))
    return b"\n".join(lines)


@st.composite
def mcap_records_mutated(draw):
    """The MCAP seed with top-level records dropped, duplicated or swapped (the framing kept intact)."""
    records, pos, end = [], len(MCAP_MAGIC), len(MCAP_SEED) - len(MCAP_MAGIC)
    while pos < end:
        length = struct.unpack_from("<Q", MCAP_SEED, pos + 1)[0]
        records.append(MCAP_SEED[pos:pos + 9 + length])
        pos += 9 + length
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(records) - 1))
        op = draw(st.integers(0, 2))
        if op == 0:
            del records[i]
        elif op == 1:
            records.insert(i, records[i])
        else:
            k = draw(st.integers(0, len(records) - 1))
            records[i], records[k] = records[k], records[i]
        if not records:
            break
    return MCAP_MAGIC + b"".join(records) + MCAP_MAGIC


def _clean_or_valid(call, kind):
    """Run ``call``; an ImutoolError must be one line, anything else but a ``kind`` result fails."""
    try:
        result = call()
    except ImutoolError as exc:
        message = str(exc)
        assert message.strip() and "\n" not in message, f"not a one-line error: {message!r}"
        return None
    assert isinstance(result, kind), type(result)
    return result


def _load_bytes(data: bytes, suffix: str):
    with tempfile.TemporaryDirectory() as directory:
        path = Path(directory, "input" + suffix)
        path.write_bytes(data)
        return _clean_or_valid(lambda: imutool.load(path), Recording)


# --- readers -----------------------------------------------------------------------------------------

@FUZZ
@given(st.one_of(mutated(CSV_SEED), csv_rows_mutated()))
def test_csv_reader_clean_error_or_recording(data):
    rec = _load_bytes(data, ".csv")
    if rec is not None:
        assert np.isfinite(rec.time).all()


@FUZZ
@given(st.one_of(mutated(MCAP_SEED), mcap_records_mutated()))
def test_mcap_reader_clean_error_or_recording(data):
    rec = _load_bytes(data, ".mcap")
    if rec is not None:
        assert np.all(np.diff(rec.time) >= 0)


@FUZZ
@given(st.binary(max_size=2000), st.sampled_from([".csv", ".mcap"]))
def test_readers_on_arbitrary_bytes(data, suffix):
    _load_bytes(data, suffix)


ULOG_SEED = REALDATA / "ulog" / "pyulog_sample_appended_multiple.ulg"


@requires_realdata
@settings(FUZZ, max_examples=max(10, EXAMPLES // 4))
@given(st.data())
def test_ulog_reader_clean_error_or_recording(draw):
    """Byte damage anywhere in the first 96 KiB of a real ULog (definitions, subscriptions, data): pyulog
    resynchronising byte by byte took minutes on such inputs (benchmarks/fuzz.py seed 15)."""
    data = draw.draw(mutated(ULOG_SEED.read_bytes()[:96 * 1024]))
    _load_bytes(data, ".ulg")


def test_ulog_resync_before_the_file_start_is_a_clean_error():
    """A message header claiming 65535 bytes near the start of a ULog: pyulog's resync seeks before
    the file start (OSError EINVAL); found by benchmarks/fuzz.py."""
    data = b"ULog\x01\x12\x35\x01" + struct.pack("<Q", 0) + struct.pack("<HB", 65535, ord("z")) + b"\x00" * 10
    assert _load_bytes(data, ".ulg") is None


def test_ulog_nested_format_bomb_is_refused_before_pyulog_flattens_it():
    """30 formats each nesting the next 10 times: pyulog would flatten 10^30 fields (memory until killed).
    A data message holds at most 65,535 bytes, so such a subscription is damage."""
    def message(kind, body):
        return struct.pack("<HB", len(body), ord(kind)) + body
    formats = [message("F", f"t{k}:".encode() + b"".join(f"t{k + 1} f{j};".encode() for j in range(10)))
               for k in range(30)] + [message("F", b"t30:uint64_t timestamp;")]
    data = b"ULog\x01\x12\x35\x00" + bytes(8) + b"".join(formats) + message("A", b"\x00\x01\x00t0")
    with pytest.warns(UserWarning, match="oversized format 't0'"):
        assert _load_bytes(data, ".ulg") is None


# --- the calibration loader --------------------------------------------------------------------------

YAML_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=20)
KEYS = [("sensor",), ("accelerometer",), ("accelerometer", "offset"), ("accelerometer", "matrix"),
        ("accelerometer", "quality"), ("accelerometer", "method"), ("gyroscope", "offset"), ("gyroscope", "matrix"),
        ("magnetometer", "soft_iron"), ("magnetometer", "hard_iron"), ("magnetometer", "field_strength"),
        ("noise",), ("noise", "gyroscope"), ("noise", "sample_rate"), ("version",), ("created",)]


def _load_yaml_text(text: str):
    with tempfile.TemporaryDirectory() as directory:
        path = Path(directory, "cal.yaml")
        path.write_text(text, encoding="utf-8", errors="surrogateescape")
        return _clean_or_valid(lambda: load_calibration(path), Calibration)


@FUZZ
@given(st.sampled_from(KEYS), YAML_VALUES)
def test_calibration_loader_with_any_value_at_any_key(key, value):
    doc = yaml.safe_load(YAML_SEED)
    node = doc
    for part in key[:-1]:
        node = node.setdefault(part, {})
    node[key[-1]] = value
    _load_yaml_text(yaml.safe_dump(doc))


@FUZZ
@given(mutated(YAML_SEED.encode()))
def test_calibration_loader_on_mutated_bytes(data):
    with tempfile.TemporaryDirectory() as directory:
        path = Path(directory, "cal.yaml")
        path.write_bytes(data)
        _clean_or_valid(lambda: load_calibration(path), Calibration)


# --- the serial parsers ------------------------------------------------------------------------------

TEXT_STREAM = b"time,ax,ay,az,gx,gy,gz,mx,my,mz\n" + b"".join(
    b"%.2f,0.01,-0.02,9.81,0.001,0.002,-0.003,20.5,-3.1,40.2\n" % (i * 0.01) for i in range(20))
MOTIONCAL_STREAM = b"".join(b"Raw:%d,-%d,8192,1,2,3,%d,-50,300\r\n" % (i, i, 100 + i) for i in range(20))


def _witmotion_stream() -> bytes:
    packets = []
    for i in range(20):
        for kind in (0x51, 0x52, 0x54):
            body = bytes([0x55, kind]) + struct.pack("<4h", i, -i, 2048, 0)
            packets.append(body + bytes([sum(body) & 0xFF]))
    return b"".join(packets)


PARSERS = [(TextParser, TEXT_STREAM), (MotionCalParser, MOTIONCAL_STREAM), (WitMotionParser, _witmotion_stream())]


@FUZZ
@given(st.sampled_from(PARSERS), st.data(), st.integers(1, 300))
def test_serial_parsers_never_raise(parser_and_stream, data, piece):
    """Noise on the line is counted in ``rejected``, never raised; every sample has 3-vectors."""
    make, stream = parser_and_stream
    noisy = data.draw(st.one_of(mutated(stream, max_steps=6), st.binary(max_size=1000)))
    parser = make()
    samples = []
    for k in range(0, len(noisy), piece):         # in pieces, as a port delivers them
        samples += parser.feed(noisy[k:k + piece])
    samples += parser.flush()
    for sample in samples:
        assert len(sample.acc) == 3 and len(sample.gyr) == 3
        assert sample.mag is None or len(sample.mag) == 3
    if hasattr(parser, "feed_block"):             # the array path of the same parsers, where there is one
        parser = make()
        blocks = [parser.feed_block(noisy[k:k + piece]) for k in range(0, len(noisy), piece)]
        blocks.append(parser.flush_block())
        assert sum(len(block) for block in blocks) == len(samples)


# --- the command line ---------------------------------------------------------------------------------

def _cli_inputs():
    """A few fixed mutations (reproducible without hypothesis): cut, flipped and overwritten files."""
    rng = np.random.default_rng(10)
    inputs = []
    for seed, suffix in ((CSV_SEED, ".csv"), (MCAP_SEED, ".mcap")):
        for _ in range(3):
            data = bytearray(seed)
            i = int(rng.integers(len(data) // 4, len(data)))
            data[i:i + 8] = struct.pack("<d", 1e308) if suffix == ".mcap" else b"\r1e309,"
            inputs.append((bytes(data[:int(rng.integers(i, len(data) + 1))]), suffix))
    return inputs


@pytest.mark.parametrize("number", range(6))
def test_cli_on_mutated_files_exits_0_or_1_with_one_line(imutool, tmp_path, number):
    data, suffix = _cli_inputs()[number]
    path = tmp_path / ("input" + suffix)
    path.write_bytes(data)
    for args in (("info", path), ("fuse", path, "-o", tmp_path / "out.csv")):
        proc = imutool(*args, timeout=60)
        assert "Traceback" not in proc.stderr, proc.stderr
        assert proc.returncode in (0, 1), proc.stderr
        errors = [line for line in proc.stderr.splitlines() if line.startswith("imutool: error:")]
        if proc.returncode == 1:
            assert len(errors) == 1 and proc.stderr.strip().splitlines()[-1] == errors[0], proc.stderr
        else:
            assert not errors
