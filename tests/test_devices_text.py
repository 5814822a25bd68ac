"""Generic text-line parser on byte streams (BytesIO, byte-by-byte feeding)."""

import io
import math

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
