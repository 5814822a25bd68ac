"""Long fuzzing runs: seeded mutations of sample_data/ and ../shared/realdata/ through every reader.

    python benchmarks/fuzz.py [--inputs 100000] [--seed 1] [--workers 1] [--deep] [--save DIR] [--only I]

Each input is one mutation (or a few) of a seed file, regenerated from (--seed, its index) alone, so
``--only I`` reproduces input I. Mutations are structure-aware: MCAP files are cut into their records
(and chunks decompressed into theirs) to drop, duplicate, swap or alter records, message-index entries,
statistics counts and message payloads; CSV files into rows, fields and numbers; calibration YAML into
keys, values, anchors and nesting; serial streams (text, WitMotion, MotionCal) get byte noise. Generic
byte mutations (flips, interesting values, cuts, splices) apply to every kind.

Each input runs in a worker process (``--worker``) with a 10 s time limit (the worker is killed and
replaced after that) and an address-space limit (RLIMIT_AS, 1.5 GiB over its start); peak RSS per input
is measured with /proc/self/clear_refs + VmHWM. The outcome of each input is one of: a clean error (an
ImutoolError with a one-line message), a valid result, a traceback (any other exception, or an
ImutoolError message with a newline), a hang, or over 500 MB RSS. For MCAP inputs whose Statistics
record counts the Imu/MagneticField messages, a valid result that holds a different number of samples
with no warning is "silent sample loss" (or duplication).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import select
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("IMUTOOL_REALDATA", ROOT.parent / "shared" / "realdata"))
TIME_LIMIT = 10.0
RSS_LIMIT = 500 * 2 ** 20

#: Seed files: (path, kind, imutool.load keyword options)
XIO_COLUMNS = {"time": "Time (s)", "gx": "Gyroscope X (deg/s)", "gy": "Gyroscope Y (deg/s)",
               "gz": "Gyroscope Z (deg/s)", "ax": "Accelerometer X (g)", "ay": "Accelerometer Y (g)",
               "az": "Accelerometer Z (g)", "mx": "Magnetometer X (uT)", "my": "Magnetometer Y (uT)",
               "mz": "Magnetometer Z (uT)"}
SEEDS = [
    (ROOT / "sample_data/static.csv", "recording", {}),
    (ROOT / "sample_data/figure8.csv", "recording", {}),
    (ROOT / "sample_data/figure8.mcap", "recording", {}),
    (ROOT / "sample_data/six-pose.mcap", "recording", {}),
    (ROOT / "sample_data/mag-dance.mcap", "recording", {}),
    (ROOT / "sample_data/figure8-calibration.yaml", "calibration", {}),
    (ROOT / "sample_data/mag-dance-truth.yaml", "calibration", {}),
    (SHARED / "csv/xio_fusion/sensor_data.csv", "recording",
     {"columns": XIO_COLUMNS, "gyr_unit": "deg/s", "acc_unit": "g"}),
    (SHARED / "ros2/sparkfun_razor_ros2_mcap/sparkfun_razor_ros2_mcap.mcap", "recording", {}),
    (SHARED / "mag/tomisuarez2/noisy_raw_data.csv", "recording", {}),
    (SHARED / "ros1/sparkfun_razor.bag", "recording", {}),
    (SHARED / "ulog/pyulog_sample_appended_multiple.ulg", "recording", {}),
    (SHARED / "dataflash/pymavlink_test.BIN", "recording", {}),
]
SERIAL_SEEDS = ["text", "witmotion", "motioncal"]
CSV_ROWS = 300            # seeds are cut to their first rows: as good for mutation, much faster to run
MCAP_SECONDS = 3.0        # and sample_data MCAPs to their first seconds

INTERESTING_NUMBERS = ["0", "-0", "1e308", "-1e308", "1e309", "1e-320", "nan", "NaN", "inf", "-inf", "1e165",
                       "1e100", "9" * 200, "1" + "0" * 400, "0x10", "1_000", "", " ", "1.5.5", "--1", "+",
                       "1e", "٣", "1,5", "'1'", "\"1\"", "32768", "-32769", "4294967296", "9223372036854775808"]
INTERESTING_BYTES = [b"\x00", b"\xff", b"\x7f", b"\x80", b"\r", b"\n", b"\r\n", b",", b"\"", b"#", b"\xef\xbb\xbf",
                     b"\x00" * 8, b"\xff" * 8, struct.pack("<d", float("nan")), struct.pack("<d", 1e308),
                     struct.pack("<Q", 2 ** 63), struct.pack("<I", 2 ** 31)]


# --- seeds -----------------------------------------------------------------------------------------

def load_seeds() -> list[dict]:
    """The seed files present (CSV cut to CSV_ROWS rows), with their kinds, options and, for MCAP, the
    number of Imu/MagneticField messages the original's Statistics record states."""
    seeds = []
    for path, kind, options in SEEDS:
        if not path.exists():
            continue
        data = path.read_bytes()
        if path.suffix == ".csv":
            data = b"".join(data.splitlines(keepends=True)[:CSV_ROWS])
        elif path.suffix == ".mcap" and path.is_relative_to(ROOT):
            data = _short_mcap(path)
        seeds.append({"name": str(path.relative_to(path.parents[1])), "suffix": path.suffix, "kind": kind,
                      "options": options, "data": data})
    return seeds


def _short_mcap(path: Path) -> bytes:
    """The first MCAP_SECONDS of an imutool MCAP, rewritten by imutool (still several chunks, indexes and
    statistics; a damaged file falls back to the mcap library's per-message reader, ~100× slower)."""
    import imutool
    from imutool.formats import mcap

    with tempfile.TemporaryDirectory() as directory:
        out = Path(directory, "short.mcap")
        mcap.write(imutool.load(path).slice(None, imutool.load(path).time[0] + MCAP_SECONDS), out)
        return out.read_bytes()


def serial_seed_bytes(kind: str) -> bytes:
    """A short stream of the protocol, made with the project's own fake devices' formats."""
    if kind == "text":
        lines = [f"{i * 0.01:.2f},0.01,-0.02,9.81,0.001,0.002,-0.003,20.5,-3.1,40.2" for i in range(50)]
        return ("time,ax,ay,az,gx,gy,gz,mx,my,mz\n" + "\n".join(lines) + "\n").encode()
    if kind == "motioncal":
        return "".join(f"Raw:{i},-{i},8192,1,2,3,{100 + i},-50,300\r\n" for i in range(50)).encode()
    packets = []
    for i in range(50):
        for kind_byte in (0x51, 0x52, 0x54, 0x50):
            payload = struct.pack("<4h", i, -i, 2048, 0)
            body = bytes([0x55, kind_byte]) + payload
            packets.append(body + bytes([sum(body) & 0xFF]))
    return b"".join(packets)


# --- mutations -------------------------------------------------------------------------------------

def mutate_bytes(data: bytes, rng: random.Random, other: bytes) -> tuple[bytes, str]:
    """One generic byte-level mutation."""
    if not data:
        return rng.choice(INTERESTING_BYTES), "empty -> bytes"
    op = rng.randrange(8)
    i = rng.randrange(len(data))
    j = min(len(data), i + rng.choice([1, 2, 4, 8, 64, 1024, 65536]))
    if op == 0:
        return data[:i] + bytes([data[i] ^ (1 << rng.randrange(8))]) + data[i + 1:], f"bit flip @{i}"
    if op == 1:
        value = rng.choice(INTERESTING_BYTES)
        return data[:i] + value + data[i + len(value):], f"overwrite {value!r} @{i}"
    if op == 2:
        return data[:i] + data[j:], f"delete {i}:{j}"
    if op == 3:
        return data[:j] + data[i:j] + data[j:], f"duplicate {i}:{j}"
    if op == 4:
        return data[:i], f"truncate @{i}"
    if op == 5:
        return data[:i] + rng.randbytes(rng.choice([1, 8, 100])) + data[i:], f"insert random @{i}"
    if op == 6 and other:
        k = rng.randrange(len(other))
        return data[:i] + other[k:k + rng.choice([16, 1024, 1 << 20])], f"splice @{i} with other @{k}"
    return data[:i] + bytes(rng.randrange(256) for _ in range(j - i)) + data[j:], f"randomise {i}:{j}"


def mutate_csv(data: bytes, rng: random.Random) -> tuple[bytes, str]:
    """Row, field and number mutations of a CSV."""
    lines = data.split(b"\n")
    if len(lines) < 3:
        return data, "csv: too short"
    i = rng.randrange(len(lines))
    op = rng.randrange(9)
    if op == 0:
        del lines[i]
        what = f"drop row {i}"
    elif op == 1:
        lines.insert(i, lines[rng.randrange(len(lines))])
        what = f"duplicate a row at {i}"
    elif op == 2:
        k = rng.randrange(len(lines))
        lines[i], lines[k] = lines[k], lines[i]
        what = f"swap rows {i},{k}"
    elif op == 3 or op == 4:
        fields = lines[i].split(b",")
        f = rng.randrange(len(fields))
        number = rng.choice(INTERESTING_NUMBERS)
        fields[f] = number.encode()
        lines[i] = b",".join(fields)
        what = f"row {i} field {f} = {number[:20]!r}"
    elif op == 5:
        fields = lines[i].split(b",")
        if rng.random() < 0.5 and len(fields) > 1:
            del fields[rng.randrange(len(fields))]
            what = f"row {i}: drop a field"
        else:
            fields.insert(rng.randrange(len(fields) + 1), b"1.0")
            what = f"row {i}: add a field"
        lines[i] = b",".join(fields)
    elif op == 6:
        lines[i] = lines[i] + b"," + b"9" * rng.choice([1000, 70_000, 1_000_000])
        what = f"row {i}: long line"
    elif op == 7:
        sep = rng.choice([b";", b"\t", b" ", b"\r", b"\"", b",,"])
        lines[i] = lines[i].replace(b",", sep)
        what = f"row {i}: separator {sep!r}"
    else:
        name = rng.choice(lines[0].split(b",") or [b"x"])
        lines[0] = lines[0].replace(name, rng.choice([b"", b"time", b"ax", b"x"]), 1)
        what = "header name"
    return b"\n".join(lines), "csv: " + what


def mutate_yaml(data: bytes, rng: random.Random) -> tuple[bytes, str]:
    """Values, keys, anchors and nesting of a calibration YAML."""
    text = data.decode()
    lines = text.split("\n")
    i = rng.randrange(len(lines))
    op = rng.randrange(6)
    if op == 0:
        number = rng.choice(INTERESTING_NUMBERS + ["[]", "{}", "[1, 2]", "abc", "true", "null", "5", "~"])
        line = lines[i]
        if ":" in line:
            lines[i] = line.split(":", 1)[0] + ": " + number
        return "\n".join(lines).encode(), f"yaml: line {i} value = {number[:20]!r}"
    if op == 1:
        import re
        numbers = list(re.finditer(r"-?\d+\.?\d*(e-?\d+)?", text))
        if numbers:
            m = rng.choice(numbers)
            number = rng.choice(INTERESTING_NUMBERS)
            return (text[:m.start()] + number + text[m.end():]).encode(), f"yaml: number -> {number[:20]!r}"
    if op == 2:
        del lines[i]
        return "\n".join(lines).encode(), f"yaml: drop line {i}"
    if op == 3:
        depth = rng.choice([5, 50, 500, 5000])
        lines.insert(i, "deep: " + "[" * depth + "]" * depth)
        return "\n".join(lines).encode(), f"yaml: nesting {depth}"
    if op == 4:
        width, levels = rng.choice([(2, 5), (9, 9), (10, 30)])
        bomb = ['b0: &b0 ["x"]'] + [f"b{k}: &b{k} [" + ", ".join([f"*b{k - 1}"] * width) + "]"
                                    for k in range(1, levels)]
        return ("\n".join(bomb) + "\n" + text.replace("quality: {", f"quality: {{bomb: *b{levels - 1}, ", 1)
                ).encode(), f"yaml: alias bomb {width}^{levels}"
    key = rng.choice(["sensor", "quality", "method", "noise", "matrix", "offset", "version", "format"])
    return (text + f"\n{key}: {rng.choice(['5', 'abc', '[1, 2]', '{a: 1}', '&x [*x]'])}\n").encode(), f"yaml: add {key}"


# MCAP: magic, records [opcode u8][length u64][body], magic.  Opcodes (MCAP spec):
OP_NAMES = {1: "Header", 2: "Footer", 3: "Schema", 4: "Channel", 5: "Message", 6: "Chunk", 7: "MessageIndex",
            8: "ChunkIndex", 9: "Attachment", 10: "AttachmentIndex", 11: "Statistics", 12: "Metadata",
            13: "MetadataIndex", 14: "SummaryOffset", 15: "DataEnd"}
MAGIC = b"\x89MCAP0\r\n"


def split_records(data: bytes) -> list[tuple[int, bytes]] | None:
    """(opcode, body) of each record between the magics, or None when the framing is not intact."""
    if not (data.startswith(MAGIC) and data.endswith(MAGIC)):
        return None
    records, pos, end = [], len(MAGIC), len(data) - len(MAGIC)
    while pos < end:
        if pos + 9 > end:
            return None
        op, length = struct.unpack_from("<BQ", data, pos)
        if pos + 9 + length > end:
            return None
        records.append((op, data[pos + 9:pos + 9 + length]))
        pos += 9 + length
    return records


def join_records(records, inner: bool = False) -> bytes:
    body = b"".join(struct.pack("<BQ", op, len(b)) + b for op, b in records)
    return body if inner else MAGIC + body + MAGIC


def _chunk_parts(body: bytes):
    """(start, end, compression, records bytes) of a Chunk body, records decompressed."""
    start, end, size, crc = struct.unpack_from("<QQQI", body, 0)
    n = struct.unpack_from("<I", body, 28)[0]
    compression = body[32:32 + n].decode()
    length = struct.unpack_from("<Q", body, 32 + n)[0]
    payload = body[40 + n:40 + n + length]
    if compression == "zstd":
        import zstandard
        payload = zstandard.ZstdDecompressor().decompress(payload, max_output_size=size)
    elif compression == "lz4":
        import lz4.frame
        payload = lz4.frame.decompress(payload)
    return start, end, compression, payload


def _chunk_body(start, end, compression, payload, keep_crc: bool) -> bytes:
    crc = zlib.crc32(payload) if keep_crc else 0
    size = len(payload)
    if compression == "zstd":
        import zstandard
        packed = zstandard.ZstdCompressor(level=1).compress(payload)
    elif compression == "lz4":
        import lz4.frame
        packed = lz4.frame.compress(payload)
    else:
        packed = payload
    name = compression.encode()
    return struct.pack("<QQQI", start, end, size, crc) + struct.pack("<I", len(name)) + name + \
        struct.pack("<Q", len(packed)) + packed


def _inner_records(payload: bytes):
    out, pos = [], 0
    while pos + 9 <= len(payload):
        op, length = struct.unpack_from("<BQ", payload, pos)
        out.append((op, payload[pos + 9:pos + 9 + length]))
        pos += 9 + length
    return out


def mutate_mcap(data: bytes, rng: random.Random) -> tuple[bytes, str]:
    """A record-level mutation: records dropped, duplicated, swapped; message-index entries dropped or
    duplicated; statistics counts changed; a message inside a chunk altered, dropped or duplicated
    (the chunk recompressed, its CRC recomputed or zeroed)."""
    records = split_records(data)
    if not records:
        return data, "mcap: framing not intact"
    op = rng.randrange(8)
    i = rng.randrange(len(records))
    name = OP_NAMES.get(records[i][0], str(records[i][0]))
    if op == 0:
        del records[i]
        return join_records(records), f"mcap: drop record {i} ({name})"
    if op == 1:
        records.insert(i, records[i])
        return join_records(records), f"mcap: duplicate record {i} ({name})"
    if op == 2:
        k = rng.randrange(len(records))
        records[i], records[k] = records[k], records[i]
        return join_records(records), f"mcap: swap records {i},{k}"
    if op == 3:
        indexes = [k for k, (o, body) in enumerate(records) if o == 7 and len(body) >= 6]
        if indexes:
            k = rng.choice(indexes)
            body = records[k][1]
            channel, length = struct.unpack_from("<HI", body, 0)
            entries = [body[6 + 16 * e:22 + 16 * e] for e in range(min(length, len(body) - 6) // 16)]
            if entries:
                e = rng.randrange(len(entries))
                action = rng.choice(["drop", "duplicate", "offset"])
                if action == "drop":
                    del entries[e]
                elif action == "duplicate":
                    entries.insert(e, entries[e])
                else:
                    t, off = struct.unpack("<QQ", entries[e])
                    entries[e] = struct.pack("<QQ", t, off + rng.choice([1, 9, -9, 1 << 20]) & (2 ** 64 - 1))
                records[k] = (7, struct.pack("<HI", channel, 16 * len(entries)) + b"".join(entries))
                return join_records(records), f"mcap: message index {k} entry {e} {action}"
    if op == 4:
        stats = [k for k, (o, body) in enumerate(records) if o == 11 and len(body) >= 8]
        if stats:
            k = stats[0]
            body = bytearray(records[k][1])
            count = struct.unpack_from("<Q", body, 0)[0]
            new = max(0, count + rng.choice([-1, 1, -100, 10 ** 6]))
            struct.pack_into("<Q", body, 0, new)
            records[k] = (11, bytes(body))
            return join_records(records), f"mcap: statistics message_count {count} -> {new}"
    if op in (5, 6):
        chunks = [k for k, (o, _) in enumerate(records) if o == 6]
        if chunks:
            k = rng.choice(chunks)
            try:
                start, end, compression, payload = _chunk_parts(records[k][1])
            except Exception:
                return data, "mcap: chunk not readable"
            inner = _inner_records(payload)
            if inner:
                j = rng.randrange(len(inner))
                action = rng.choice(["drop", "duplicate", "bytes", "float"])
                iop, body = inner[j]
                if action == "drop":
                    del inner[j]
                elif action == "duplicate":
                    inner.insert(j, inner[j])
                elif action == "bytes":
                    inner[j] = (iop, mutate_bytes(body, rng, b"")[0])
                else:
                    at = rng.randrange(max(1, len(body) - 8))
                    value = rng.choice([1e308, -1e308, float("nan"), float("inf"), 1e159, 0.0, -1e-300])
                    inner[j] = (iop, body[:at] + struct.pack("<d", value) + body[at + 8:])
                keep_crc = rng.random() < 0.5
                records[k] = (6, _chunk_body(start, end, compression, join_records(inner, inner=True), keep_crc))
                crc = "kept" if keep_crc else "0"
                return join_records(records), (f"mcap: chunk {k} inner record {j} ({OP_NAMES.get(iop, iop)}) "
                                               f"{action}, crc {crc}")
    if op == 7:
        opcode, body = records[i]
        if body:
            body, what = mutate_bytes(body, rng, b"")
            records[i] = (opcode, body)
            return join_records(records), f"mcap: record {i} ({name}) body: {what}"
    body, what = mutate_bytes(data, rng, b"")
    return body, "mcap: " + what


def statistics_count(data: bytes) -> int | None:
    """Messages on Imu/MagneticField channels by the file's Statistics record (None without one, or when
    the top-level Channel/Schema records do not name every counted channel's schema)."""
    records = split_records(data)
    if not records:
        return None
    schemas, channels, stats = {}, {}, None
    for op, body in records:
        try:
            if op == 3:
                sid, n = struct.unpack_from("<HI", body, 0)
                schemas[sid] = body[6:6 + n].decode()
            elif op == 4:
                cid, sid, n = struct.unpack_from("<HHI", body, 0)
                channels[cid] = sid
            elif op == 11:
                stats = body
        except (struct.error, UnicodeDecodeError):
            return None
    if stats is None:
        return None
    try:
        length = struct.unpack_from("<I", stats, 42)[0]
        counts = [struct.unpack_from("<HQ", stats, 46 + 10 * k) for k in range(length // 10)]
    except struct.error:
        return None
    wanted = ("sensor_msgs/msg/Imu", "sensor_msgs/msg/MagneticField")
    if not counts or any(channels.get(cid) not in schemas for cid, _ in counts):
        return None       # a counted channel whose (summary) Channel or Schema record is gone: cannot tell
    return sum(count for cid, count in counts if schemas[channels[cid]] in wanted)


def make_input(seeds: list[dict], seed: int, index: int, serial=SERIAL_SEEDS) -> dict:
    """Input ``index`` of run ``seed``: a seed file (or a ``serial`` stream), 1–3 mutations, a description."""
    rng = random.Random(seed * 1_000_003 + index)
    pool = seeds + [{"name": f"serial:{k}", "suffix": ".bin", "kind": "serial:" + k, "options": {},
                     "data": serial_seed_bytes(k)} for k in serial]
    base = rng.choice(pool)
    data, steps = base["data"], []
    for _ in range(rng.choice([1, 1, 1, 2, 3])):
        if base["suffix"] == ".mcap" and rng.random() < 0.7:
            data, what = mutate_mcap(data, rng)
        elif base["suffix"] == ".csv" and rng.random() < 0.7:
            data, what = mutate_csv(data, rng)
        elif base["suffix"] == ".yaml" and rng.random() < 0.7:
            try:
                data, what = mutate_yaml(data, rng)
            except UnicodeDecodeError:
                data, what = mutate_bytes(data, rng, b"")
        else:
            data, what = mutate_bytes(data, rng, rng.choice(pool)["data"])
        steps.append(what)
    return {"index": index, "seed": base["name"], "suffix": base["suffix"], "kind": base["kind"],
            "options": base["options"], "data": data, "mutation": "; ".join(steps)}


# --- the worker ------------------------------------------------------------------------------------

def _downstream(rec) -> None:
    """What the commands do with a recording read: summary (info), fusion (fuse), the fits (calibrate)."""
    import imutool
    from imutool.calibration import accel, gyro
    from imutool.calibration.mag import calibrate_mag
    from imutool.errors import ImutoolError
    from imutool.summary import format_summary, summarize

    format_summary(summarize(rec))
    steps = [lambda: imutool.fuse(rec), lambda: gyro.calibrate(rec), lambda: accel.calibrate(rec)]
    if rec.has_mag:
        steps.append(lambda: calibrate_mag(rec.mag, time=rec.mag_time))
    for step in steps:
        try:
            step()
        except ImutoolError as exc:
            if "\n" in str(exc):
                raise
            continue


def worker(deep: bool) -> None:
    """Run inputs named on stdin (JSON lines) in this process; answer one JSON line each; with ``deep``,
    a recording read is also summarised, fused and fitted."""
    import resource
    import traceback
    import warnings

    import imutool
    from imutool.calibration.model import load_calibration
    from imutool.devices.motioncal import MotionCalParser
    from imutool.devices.text import TextParser
    from imutool.devices.witmotion import WitMotionParser
    from imutool.errors import ImutoolError

    parsers = {"serial:text": TextParser, "serial:witmotion": WitMotionParser, "serial:motioncal": MotionCalParser}
    answers = os.fdopen(os.dup(1), "w", buffering=1)   # the answers' channel; a library's print goes to stderr
    os.dup2(2, 1)
    if "asan" not in os.environ.get("LD_PRELOAD", ""):     # ASan reserves terabytes of address space
        resource.setrlimit(resource.RLIMIT_AS, (_status("VmSize") + 1536 * 2 ** 20, resource.RLIM_INFINITY))
    for line in sys.stdin:
        job = json.loads(line)
        _reset_peak()
        result = {"outcome": "valid", "samples": None, "warned": False}
        start = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                if job["kind"] == "recording":
                    rec = imutool.load(job["path"], **job["options"])
                    mag = len(rec.mag_time) if rec.mag is not None else 0
                    result["samples"] = len(rec.time) + mag
                    if deep:
                        _downstream(rec)
                elif job["kind"] == "calibration":
                    load_calibration(job["path"])
                else:
                    data = Path(job["path"]).read_bytes()
                    parser = parsers[job["kind"]]()
                    for k in range(0, len(data), 257):      # fed in odd pieces, as a port delivers them
                        parser.feed(data[k:k + 257])
                    parser.flush()
                    if hasattr(parser, "feed_block"):      # the array path, where a parser has one
                        parser = parsers[job["kind"]]()
                        for k in range(0, len(data), 257):
                            parser.feed_block(data[k:k + 257])
                        parser.flush_block()
            except ImutoolError as exc:
                one_line = "\n" not in str(exc) and str(exc).strip()
                result = {"outcome": "clean" if one_line else "traceback",
                          "error": f"ImutoolError (not one line): {str(exc)[:300]!r}"}
            except MemoryError:
                result = {"outcome": "memory", "error": "MemoryError"}
            except Exception as exc:  # noqa: BLE001 - this is what the fuzzer looks for
                frame = traceback.extract_tb(exc.__traceback__)[-1]
                result = {"outcome": "traceback",
                          "error": f"{type(exc).__name__}: {str(exc)[:200]} "
                                   f"({Path(frame.filename).name}:{frame.lineno})"}
            result["warned"] = bool(caught)
        result["seconds"] = time.perf_counter() - start
        result["rss"] = _status("VmHWM")
        answers.write(json.dumps(result) + "\n")


def _status(key: str) -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    return 0


def _reset_peak() -> None:
    try:
        with open("/proc/self/clear_refs", "w") as refs:
            refs.write("5")      # resets VmHWM to the current RSS (Linux >= 4.0)
    except OSError:
        pass


class Worker:
    """A worker subprocess fed one input at a time, killed and restarted after a hang."""

    def __init__(self, directory: str, number: int, deep: bool, log):
        self.directory, self.number, self.deep, self.log = directory, number, deep, log
        self.proc, self.job, self.sent = None, None, 0.0
        self.start()

    def start(self):
        self.proc = subprocess.Popen([sys.executable, __file__, "--worker"] + ["--deep"] * self.deep,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.log,
                                     text=True, bufsize=1,
                                     env=dict(os.environ, OPENBLAS_NUM_THREADS="1"))

    def send(self, job: dict) -> None:
        path = os.path.join(self.directory, f"input{self.number}{job['suffix']}")
        Path(path).write_bytes(job["data"])
        self.job, self.sent = job, time.perf_counter()
        try:
            self.proc.stdin.write(json.dumps({"path": path, "kind": job["kind"], "options": job["options"]}) + "\n")
            self.proc.stdin.flush()
        except BrokenPipeError:
            pass                                   # receive() sees the dead worker

    def receive(self) -> dict:
        """The answer to the job sent (call when stdout is readable or the time limit has passed)."""
        if time.perf_counter() - self.sent >= TIME_LIMIT:
            self.restart()
            return {"outcome": "hang", "error": f"no answer in {TIME_LIMIT:g} s"}
        line = self.proc.stdout.readline()
        if not line:
            code = self.proc.wait()
            self.restart()
            return {"outcome": "crash" if code < 0 else "traceback",
                    "error": f"worker killed by signal {-code}" if code < 0 else f"worker exited {code}"}
        return json.loads(line)

    def run(self, job: dict) -> dict:
        self.send(job)
        select.select([self.proc.stdout], [], [], TIME_LIMIT)
        return self.receive()

    def restart(self):
        self.proc.kill()
        self.proc.wait()
        self.start()

    def close(self):
        self.proc.stdin.close()
        self.proc.wait()


# --- the run ---------------------------------------------------------------------------------------

OUTCOMES = ["clean", "valid", "traceback", "crash", "hang", "memory", "over 500 MB RSS", "silent loss",
            "silent duplication"]


def classify(job: dict, result: dict, expected: dict) -> str:
    outcome = result["outcome"]
    if outcome == "valid" and result.get("rss", 0) > RSS_LIMIT:
        return "over 500 MB RSS"
    if outcome == "valid" and job["suffix"] == ".mcap" and result.get("samples") is not None \
            and not result["warned"] and expected.get(job["seed"]):
        stated = statistics_count(job["data"])
        if stated is not None:
            if result["samples"] < stated:
                return "silent loss"
            if result["samples"] > stated:
                return "silent duplication"
    return outcome


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--inputs", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--save", metavar="DIR", help="write each failing input here (index + mutation in the name)")
    parser.add_argument("--only", type=int, metavar="I", help="run input I only and print its result")
    parser.add_argument("--show", type=int, default=5, help="failures of each kind to list")
    parser.add_argument("--deep", action="store_true",
                        help="also summarise, fuse and calibrate every recording read (slower)")
    parser.add_argument("--suffixes", metavar=".ulg,.mcap",
                        help="only the seed files of these suffixes (.bin: the serial streams); the inputs "
                             "then differ from an unrestricted run's (give the same --suffixes with --only)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args.deep)
        return
    seeds = load_seeds()
    serial = SERIAL_SEEDS
    if args.suffixes:
        wanted = {suffix.strip().lower() for suffix in args.suffixes.split(",")}
        seeds = [s for s in seeds if s["suffix"].lower() in wanted]
        serial = SERIAL_SEEDS if ".bin" in wanted else []
    directory = tempfile.mkdtemp(prefix="imutool-fuzz-", dir="/dev/shm" if os.path.isdir("/dev/shm") else None)
    log_path = os.path.join(directory, "workers.log")
    log = open(log_path, "w")
    workers = [Worker(directory, k, args.deep, log) for k in range(args.workers)]
    expected = _consistent_mcap_seeds(seeds, workers[0])
    indexes = [args.only] if args.only is not None else range(args.inputs)
    counts = dict.fromkeys(OUTCOMES, 0)
    listed: dict[str, list] = {}
    start = time.perf_counter()
    print(f"imutool fuzz: {len(seeds)} seed files + {len(serial)} serial streams, seed {args.seed}, "
          f"{len(indexes)} inputs, {args.workers} worker(s)", flush=True)
    pending = iter(indexes)
    busy = [w for w in workers if _submit(w, pending, seeds, args.seed, serial)]
    while busy:
        deadline = min(w.sent for w in busy) + TIME_LIMIT
        readable, _, _ = select.select([w.proc.stdout for w in busy], [], [], max(0.0, deadline - time.perf_counter()))
        for w in [w for w in busy if w.proc.stdout in readable or time.perf_counter() - w.sent >= TIME_LIMIT]:
            job, result = w.job, w.receive()
            outcome = classify(job, result, expected)
            counts[outcome] += 1
            if outcome not in ("clean", "valid"):
                listed.setdefault(outcome, []).append((job, result))
                if args.save:
                    os.makedirs(args.save, exist_ok=True)
                    name = f"{outcome.replace(' ', '-')}-{job['index']}{job['suffix']}"
                    Path(args.save, name).write_bytes(job["data"])
            if args.only is not None:
                print(json.dumps(result), job["seed"], job["mutation"])
            if not _submit(w, pending, seeds, args.seed, serial):
                busy.remove(w)
            done = sum(counts.values())
            if done % 5000 == 0:
                print(f"  {done} inputs, {done / (time.perf_counter() - start):.0f}/s, "
                      + ", ".join(f"{k} {v}" for k, v in counts.items() if v), flush=True)
    elapsed = time.perf_counter() - start
    for w in workers:
        w.close()
    _report(counts, listed, elapsed, args.show)
    log.close()
    errors = Path(log_path).read_text(errors="replace")
    sanitizer = errors.count("ERROR: AddressSanitizer") + errors.count("runtime error:")
    for k in range(args.workers):
        for suffix in {s["suffix"] for s in seeds} | {".bin"}:
            Path(directory, f"input{k}{suffix}").unlink(missing_ok=True)
    if errors.strip():
        print(f"\nworkers' stderr: {log_path} ({len(errors.splitlines())} lines, {sanitizer} sanitizer reports)")
    else:
        print("\nworkers' stderr: empty (0 sanitizer reports)")
        Path(log_path).unlink()
        os.rmdir(directory)


def _submit(w, pending, seeds, seed, serial) -> bool:
    index = next(pending, None)
    if index is None:
        return False
    w.send(make_input(seeds, seed, index, serial))
    return True


def _consistent_mcap_seeds(seeds, w) -> dict:
    """MCAP seeds whose unmutated read matches their Statistics count (the loss check uses only these)."""
    ok = {}
    for s in seeds:
        if s["suffix"] == ".mcap":
            result = w.run({"suffix": s["suffix"], "kind": s["kind"], "options": s["options"], "data": s["data"]})
            ok[s["name"]] = result.get("samples") is not None and result["samples"] == statistics_count(s["data"])
    return ok


def _report(counts, listed, elapsed, show):
    total = sum(counts.values())
    print(f"\n{total} inputs in {elapsed:.0f} s ({total / max(elapsed, 1e-9):.0f} inputs/s)")
    for name in OUTCOMES:
        print(f"  {name:<20} {counts[name]}")
    for name, items in listed.items():
        print(f"\n{name}: {len(items)}, the first (distinct) ones:")
        seen, shown = set(), 0
        for job, result in items:
            key = result.get("error", "")[:80]
            if name == "traceback" and key in seen:
                continue          # one example of each distinct traceback
            seen.add(key)
            stated = statistics_count(job["data"]) if job["suffix"] == ".mcap" else "-"
            print(f"  #{job['index']} {job['seed']} [{job['mutation'][:160]}]: {result.get('error', '')} "
                  f"(samples {result.get('samples')}, stated {stated})")
            shown += 1
            if shown >= show:
                break


if __name__ == "__main__":
    main()
