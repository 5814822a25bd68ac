"""Reading speed of bags, flight logs and MCAP: ``imutool.load`` next to the reference library's own loop.

    python benchmarks/bench_readers.py [--copies 20] [--repeat 3] [--realdata ../shared/realdata] [--ros1]

Each line: IMU samples, our wall time and samples/s, the reference's, the ratio (best of --repeat runs,
same process, same file) and the load average. For bz2 bags two more lines give the decompression alone
(the chunks one after the other, in one thread) by imutool's bzip2 decoder and by libbz2 (the bz2
module), its share of imutool's time, and the ratio imutool would reach if nothing but decompressing were
left, on one core and on every core imutool's threads use; and imutool's CPU time (all its threads, less
sensitive to the load than the wall clock) with the speed it gives on free cores. The references are what a user would write with
each library:

- ROS 1 bag: rosbags ``rosbag1.Reader`` + ``Typestore.deserialize_ros1`` of every Imu and MagneticField
  message. Files: the real phidgets bag (bz2 chunks), and its messages ×--copies (each copy's stamps shifted
  by its duration) rewritten by rosbags' writer uncompressed, with lz4 and with bz2.
- ROS 1 MCAP (``mcap convert`` style): the mcap library's ``iter_messages`` + rosbags ``deserialize_ros1``.
- ROS 2 sqlite3 bag: rosbags ``rosbag2.Reader`` + ``deserialize_cdr``.
- MCAP (cdr, written by imutool): mcap's ``make_reader`` + mcap_ros2 ``iter_decoded_messages``.
- PX4 ULog: pyulog's ``ULog(file, [topics])``, the library's own per-message loop (it gives numpy arrays at
  the end); imutool decodes the file itself (formats/ulog.py).
- ArduPilot DataFlash: pymavlink ``recv_match`` of every IMU and MAG message (which imutool calls too).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

IMU_MAG = ("sensor_msgs/msg/Imu", "sensor_msgs/msg/MagneticField")


def best(call, repeat: int, clock=time.perf_counter) -> float:
    runs = []
    for _ in range(repeat):
        start = clock()
        call()
        runs.append(clock() - start)
    return min(runs)


def load_average() -> str:
    import os
    return "load " + " ".join(f"{x:.1f}" for x in os.getloadavg())


def report(label: str, samples: int, ours: float, reference: float, peer: str) -> None:
    print(f"{label:<34} {samples:>9} IMU samples  imutool {ours * 1e3:8.1f} ms {samples / ours / 1e3:8.0f} k/s   "
          f"{peer} {reference * 1e3:8.1f} ms {samples / reference / 1e3:7.0f} k/s   x{reference / ours:5.1f}   "
          f"{load_average()}")


def rosbags_loop(path: Path, ros2: bool = False) -> int:
    """Every Imu and MagneticField message of a ROS 1 (or 2) bag, deserialised by rosbags."""
    from rosbags import rosbag1, rosbag2
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    deserialize, count = store.deserialize_cdr if ros2 else store.deserialize_ros1, 0
    with (rosbag2 if ros2 else rosbag1).Reader(path) as reader:
        wanted = [c for c in reader.connections if c.msgtype in IMU_MAG]
        for connection, _, raw in reader.messages(connections=wanted):
            deserialize(raw, connection.msgtype)
            count += 1
    return count


def mcap_ros1_loop(path: Path) -> int:
    from mcap.reader import make_reader
    from rosbags.typesys import Stores, get_typestore
    store, count = get_typestore(Stores.ROS1_NOETIC), 0
    with open(path, "rb") as stream:
        for schema, _, message in make_reader(stream).iter_messages():
            store.deserialize_ros1(message.data, schema.name.replace("/", "/msg/", 1))
            count += 1
    return count


def mcap_cdr_loop(path: Path) -> int:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    count = 0
    with open(path, "rb") as stream:
        for _ in make_reader(stream, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            count += 1
    return count


def pyulog_parse(path: Path) -> None:
    from pyulog import ULog

    from imutool.formats import ulog
    ULog(str(path), sorted(set(ulog.IMU_TOPICS + ulog.MAG_TOPICS)))


def bz2_alone(path: Path, ours: bool) -> None:
    """Decompress every chunk of a bz2 ROS 1 bag, one after the other (nothing else), with imutool's decoder
    (``ours``) or the bz2 module (libbz2)."""
    import bz2

    from imutool.formats._bunzip import decompress
    from imutool.formats.rosbag import _Ros1Bag
    data = path.read_bytes()
    for chunk in _Ros1Bag(data, str(path)).chunks:
        raw = data[chunk.start:chunk.start + chunk.length]
        if ours:
            decompress(raw, chunk.size)
        else:
            bz2.decompress(raw)


def pymavlink_loop(path: Path) -> int:
    from pymavlink import DFReader
    reader, count = DFReader.DFReader_binary(str(path), zero_time_base=False), 0
    while reader.recv_match(type=["IMU", "IMU2", "IMU3", "MAG", "MAG2", "MAG3"]) is not None:
        count += 1
    return count


def longer_bag(source: Path, dest: Path, copies: int, compression: str | None) -> None:
    """``source``'s messages ``copies`` times, each copy's header stamps and bag times shifted by its span."""
    from rosbags.rosbag1 import Reader, Writer
    writer = Writer(dest)
    if compression:
        writer.set_compression(getattr(Writer.CompressionFormat, compression.upper()))
    with Reader(source) as reader, writer:
        span = (reader.end_time - reader.start_time) // 10**9 + 1
        conns = {c.id: writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest)
                 for c in reader.connections}
        messages = list(reader.messages())
        for copy in range(copies):
            for connection, timestamp, raw in messages:
                sec = int.from_bytes(raw[4:8], "little") + copy * span
                writer.write(conns[connection.id], timestamp + copy * span * 10**9,
                             raw[:4] + sec.to_bytes(4, "little") + raw[8:])


def ros1_mcap(source: Path, dest: Path) -> None:
    """``source`` (a ROS 1 bag) as MCAP with ros1 encoding, as ``mcap convert`` writes it."""
    from mcap.writer import Writer
    from rosbags.rosbag1 import Reader
    with open(dest, "wb") as stream, Reader(source) as reader:
        writer = Writer(stream)
        writer.start()
        channels = {}
        for c in reader.connections:
            schema = writer.register_schema(c.msgtype.replace("/msg/", "/"), "ros1msg", c.msgdef.data.encode())
            channels[c.id] = writer.register_channel(c.topic, "ros1", schema)
        for c, timestamp, raw in reader.messages():
            writer.add_message(channels[c.id], timestamp, raw, timestamp)
        writer.finish()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copies", type=int, default=20, help="copies of the phidgets bag in the long bags")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--ros1", action="store_true", help="only the ROS 1 bags")
    parser.add_argument("--realdata", type=Path, default=Path(__file__).resolve().parents[1].parent / "shared"
                        / "realdata")
    args = parser.parse_args()
    import imutool
    real, repeat = args.realdata, args.repeat

    def row(label, path, peer_call, peer):
        samples = len(imutool.load(path))
        ours_time, reference = best(lambda: imutool.load(path), repeat), best(lambda: peer_call(path), repeat)
        report(label, samples, ours_time, reference, peer)
        if "bz2" in label:
            import os

            from imutool.formats.rosbag import READ_THREADS
            cores = min(READ_THREADS, os.cpu_count() or 1)
            cpu = best(lambda: imutool.load(path), repeat, time.process_time)
            print(f"{'':<34} imutool's CPU time (every thread) {cpu * 1e3:8.1f} ms: {samples / cpu / 1e3:6.0f} k "
                  f"samples per CPU-second, at most {samples / (cpu / cores) / 1e3:5.0f} k/s on {cores} free cores  "
                  f"{load_average()}")
            for ours, decoder in ((True, "imutool's bzip2 decoder"), (False, "libbz2 (bz2 module)")):
                alone = best(lambda: bz2_alone(path, ours), repeat)
                print(f"{'':<34} {decoder:<23} alone, one thread {alone * 1e3:8.1f} ms "
                      f"{samples / alone / 1e3:6.0f} k/s = {alone / ours_time:4.0%} of imutool's time; "
                      f"bound x{reference / alone:4.1f} on one core, x{reference / (alone / cores):4.1f} on "
                      f"{cores}   {load_average()}")

    import os
    print(f"load average {' '.join(f'{x:.1f}' for x in os.getloadavg())} on {os.cpu_count()} cores")

    phidgets = real / "ros1" / "phidgets_imu_upside_down.bag"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        row("ROS 1 bag, phidgets (bz2)", phidgets, rosbags_loop, "rosbags")
        for compression in (None, "lz4", "bz2"):
            path = tmp / f"long-{compression}.bag"
            longer_bag(phidgets, path, args.copies, compression)
            row(f"ROS 1 bag x{args.copies} ({compression or 'uncompressed'})", path, rosbags_loop, "rosbags")
        if args.ros1:
            return
        path = tmp / "phidgets-ros1.mcap"
        ros1_mcap(phidgets, path)
        row("MCAP ros1, phidgets", path, mcap_ros1_loop, "mcap+rosbags")
        row("ROS 2 bag sqlite3, razor", real / "ros2" / "sparkfun_razor_ros2_sqlite3",
            lambda path: rosbags_loop(path, ros2=True), "rosbags")
        path = tmp / "imutool.mcap"
        n = 13964 * args.copies
        imutool.save(imutool.Recording(time=np.arange(n) / 250.0, acc=np.ones((n, 3)), gyr=np.zeros((n, 3)),
                                       mag=np.ones((n, 3)), mag_time=np.arange(n) / 250.0), path)
        row("MCAP cdr (imutool's)", path, mcap_cdr_loop, "mcap_ros2")
    for path in sorted((real / "ulog").glob("*.ulg")):
        row(f"ULog {path.name[:28]}", path, pyulog_parse, "pyulog  ")
    for path in sorted((real / "dataflash").glob("*.[bB][iI][nN]")):
        if len(imutool.load(path)):
            row(f"DataFlash {path.name[:23]}", path, pymavlink_loop, "pymavlink")


if __name__ == "__main__":
    import warnings
    warnings.simplefilter("ignore")    # the cut DataFlash log warns on every read
    main()
