"""Generic text-line parser on byte streams (BytesIO, byte-by-byte feeding)."""

import io
import math

import numpy as np
import pytest

from imutool.devices.text import TextParser
from imutool.errors import ImutoolError

BANNER = b"MPU9250 logger\r\n"


def parse(data: bytes, **options):
    parser = TextParser(**options)
    return parser.parse(io.BytesIO(data)), parser


@pytest.mark.parametrize("line, time, mag", [
    (b"0.5,1,2,3,4,5,6,7,8,9", 0.5, (7, 8, 9)),
    (b"1 2 3 4 5 6 7 8 9", None, (7, 8, 9)),
    (b"0.5\t1\t2\t3\t4\t5\t6", 0.5, None),
    (b"1;2;3;4;5;6", None, None),
])
def test_default_layouts_by_count(line, time, mag):
    samples, parser = parse(BANNER + line + b"\r\n")
    assert len(samples) == 1 and parser.rejected == {"banner or text": 1}
    s = samples[0]
    assert s.time == time and s.acc == (1, 2, 3) and s.gyr == (4, 5, 6) and s.mag == mag


def test_units_converted_once_to_si():
    samples, _ = parse(BANNER + b"1500,1,0,-1,90,0,0,0.5,0,0\n", time_unit="ms", acc_unit="g",
                       gyr_unit="deg/s", mag_unit="gauss")
    s = samples[0]
    assert s.time == pytest.approx(1.5)
    assert s.acc == pytest.approx((9.80665, 0, -9.80665))
    assert s.gyr == pytest.approx((math.pi / 2, 0, 0))
    assert s.mag == pytest.approx((50.0, 0, 0))


def test_partial_first_line_banner_garbage_and_wrong_counts_are_skipped_and_counted():
    data = (b"5,6,7,8,9\r\n"            # the tail of a line cut by opening the port
            b"1,2,3,4,5,6,7,8,9\r\n"
            b"\xff\xfe\x00garbage\r\n"
            b"1,2,3,4,5,6\r\n"          # wrong count once the layout is 9
            b"2,2,3,4,5,6,7,8,9\r\n"
            b"3,2,3,4,5,6,7,8")        # unfinished last line
    samples, parser = parse(data)
    assert [s.acc[0] for s in samples] == [1, 2]
    assert parser.rejected == {"partial first line": 1, "not text": 1, "wrong field count": 1,
                               "partial last line": 1}


def test_byte_by_byte_feeding_gives_the_same_samples():
    data = BANNER + b"".join(f"{i},{i}.5,2,3,4,5,6,7,8,9\r\n".encode() for i in range(50))
    whole, _ = parse(data)
    parser = TextParser()
    pieces = [s for b in data for s in parser.feed(bytes([b]))] + parser.flush()
    assert pieces == whole and len(whole) == 50


def test_label_value_lines_with_prefix():
    data = (b"IMU ax:1.0 ay:2.0 az:3.0 gx:0.1 gy:0.2 gz:0.3 mx:10 my:20 mz:30 t:4.5\r\n"
            b"status: ok\r\n"
            b"IMU AX=1,AY=2\r\n")
    samples, parser = parse(data, prefix="IMU ")
    assert len(samples) == 1
    s = samples[0]
    assert (s.time, s.acc, s.gyr, s.mag) == (4.5, (1, 2, 3), (0.1, 0.2, 0.3), (10, 20, 30))
    assert parser.rejected == {"other line": 1, "missing fields": 1}


def test_label_map_names_the_device_labels():
    data = b"AccX:1,AccY:2,AccZ:3,GyrX:4,GyrY:5,GyrZ:6\n"
    columns = {"ax": "AccX", "ay": "AccY", "az": "AccZ", "gx": "GyrX", "gy": "GyrY", "gz": "GyrZ"}
    samples, _ = parse(data, columns=columns)
    assert samples[0].acc == (1, 2, 3) and samples[0].gyr == (4, 5, 6)


def test_header_line_defines_the_layout():
    data = b"junk\nms,gz,gy,gx,az,ay,ax\n10,6,5,4,3,2,1\n"
    samples, parser = parse(data, columns={"time": "ms"}, time_unit="ms")
    s = samples[0]
    assert (s.time, s.acc, s.gyr) == (0.01, (1, 2, 3), (4, 5, 6))
    assert parser.rejected == {"banner or text": 1, "header line": 1}


def test_positions_map_counting_from_one():
    columns = {"time": "8", "ax": "1", "ay": "2", "az": "3", "gx": "4", "gy": "5", "gz": "6"}
    samples, parser = parse(BANNER + b"1,2,3,4,5,6,99,7.5\n1,2,3\n", columns=columns)
    assert len(samples) == 1 and samples[0].time == 7.5 and samples[0].gyr == (4, 5, 6)
    assert parser.rejected["wrong field count"] == 1


def test_unknown_column_name_is_a_clear_error():
    with pytest.raises(ImutoolError, match="unknown name.*accx"):
        TextParser(columns={"accx": "1"})


# -- line noise: what the stream so far allows ------------------------------------------------------------

def lines(rows, fmt="{:.3f}", sep=",", checksum=False):
    out = []
    for row in rows:
        line = sep.join(fmt.format(v) for v in row)
        if checksum:
            x = 0
            for byte in line.encode():
                x ^= byte
            line += f"*{x:02X}"
        out.append(line.encode() + b"\r\n")
    return out


def stream_rows(n=60, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([np.arange(n) * 0.01, rng.normal(0, 3, (n, 9))])


def test_values_equal_python_float_for_every_form():
    rng = np.random.default_rng(1)
    tokens = [f"{v:.{d}f}" for v, d in zip(rng.normal(0, 1e3, 400), rng.integers(0, 20, 400))]
    tokens += [f"{v:.17g}" for v in rng.normal(0, 1, 100)] + [f"{v:e}" for v in rng.normal(0, 1e-5, 100)]
    tokens += ["-0.0", "+1.5", "7.", "123456789012345678901234567890", "1e-320", "2E+10"]
    tokens += ["0." + "3" * 30]
    data = b"head\n" + b"".join(f"{t},0,0,0,0,0\n".encode() for t in tokens)
    samples, parser = parse(data)
    got = [s.acc[0] for s in samples]
    assert parser.rejected == {"banner or text": 1}
    assert got == [float(t) for t in tokens]
    assert math.copysign(1, got[tokens.index("-0.0")]) == -1


def test_empty_fields_and_python_only_numbers_are_rejected():
    good = b"1,2,3,4,5,6\n"
    data = b"x\n" + good * 3 + b"1,,2,3,4,5,6\n,1,2,3,4,5\n1,2,3,4,5,6,\n1,nan,3,4,5,6\n1_0,2,3,4,5,6\n" + good
    samples, parser = parse(data)
    assert len(samples) == 3 + 1 + 1        # "1,2,3,4,5,6," (a trailing separator, as Arduino loops print)
    assert parser.rejected["empty field"] == 2 and parser.rejected["bad number"] == 2


def test_numeric_form_is_learnt_then_kept():
    rows = stream_rows(80)
    data = lines(rows[:40]) + [b"0.400,1.5,2.000,3.000,4.000,5.000,6.000,7.000,8.000,9.000\r\n"] + lines(rows[41:])
    samples, parser = parse(b"hi\r\n" + b"".join(data))
    assert parser.rejected == {"banner or text": 1, "numeric form": 1}
    assert len(samples) == 79 and 0.40 not in [s.time for s in samples]


def test_a_field_printed_free_form_is_released_after_a_few_lines():
    rows = stream_rows(400)
    data = [b"hi\r\n"] + lines(rows[:40])
    for i, row in enumerate(rows[40:], 40):      # from here acc x drops trailing zeros now and then (%g)
        text = ",".join(f"{v:.3f}" for v in row).split(",")
        if i % 5 == 0:
            text[1] = f"{round(row[1], 1):.1f}"
        data.append(",".join(text).encode() + b"\r\n")
    samples, parser = parse(b"".join(data))
    assert parser.rejected["numeric form"] == 5       # the rule lets go of that field
    assert len(samples) == 400 - 5


def test_checksummed_lines():
    rows = stream_rows(60)
    data = lines(rows, checksum=True)
    data[10] = data[10].replace(b"1", b"7", 1) if b"1" in data[10] else data[10][:-5] + b"00\r\n"
    data[20] = data[20].split(b"*")[0] + b"\r\n"                       # the checksum lost
    data[30] = data[30][:-4] + b"G1\r\n"                               # not hex
    samples, parser = parse(b"boot\r\n" + b"".join(data))
    assert parser.rejected == {"banner or text": 1, "checksum error": 2, "missing checksum": 1}
    assert [s.time for s in samples] == pytest.approx([r[0] for i, r in enumerate(rows) if i not in (10, 20, 30)])


def test_nmea_dollar_and_prefix_are_covered_by_the_checksum():
    body = b"IMU,1.0,2.0,3.0,4.0,5.0,6.0"
    x = 0
    for byte in body:
        x ^= byte
    line = b"$" + body + b"*%02X\r\n" % x
    samples, parser = parse(b"\r\n" + line * 3, prefix="$IMU,")
    assert len(samples) == 3 and samples[0].acc == (1, 2, 3) and not parser.rejected


def test_a_separator_after_the_prefix_is_not_an_empty_field():
    samples, parser = parse(b"IMU,1,2,3,4,5,6\r\nIMU, 2,2,3,4,5,6\r\nIMU,,3,2,3,4,5,6\r\n", prefix="IMU")
    assert [s.acc[0] for s in samples] == [1, 2] and parser.rejected == {"empty field": 1}


def test_a_damaged_lf_does_not_take_the_next_line_with_it():
    rows = stream_rows(20)
    data = lines(rows)
    data[5] = data[5][:-1] + b"\x0b"             # LF (0x0A) with bit 0 flipped
    samples, parser = parse(b"boot\r\n" + b"".join(data))
    assert len(samples) == 20 and parser.rejected == {"banner or text": 1}
