"""Outputs onto device nodes, FIFOs, symlinks and full disks (issue 10): written through or replaced
atomically as the kind of file asks, never turned into a regular file, every failure one line.

Device nodes are private copies made with mknod in a temporary directory (the real /dev is never
touched); they need root and skip otherwise.
"""

import os
import stat
import subprocess
import threading
from pathlib import Path

import pytest

from imutool.errors import ImutoolError
from imutool.fileio import atomic_output

from conftest import imutool_command
from hostile_support import assert_one_line_error

SAMPLES = Path(__file__).resolve().parents[1] / "sample_data"
STATIC_CSV = SAMPLES / "static.csv"
FIGURE8 = SAMPLES / "figure8.mcap"
SIX_POSE = SAMPLES / "six-pose.mcap"


def _private_device(tmp_path, name, minor):
    """A character device node in tmp_path with the numbers of /dev/null (1,3) or /dev/full (1,7)."""
    path = tmp_path / name
    try:
        os.mknod(path, 0o666 | stat.S_IFCHR, os.makedev(1, minor))
    except PermissionError:
        pytest.skip("mknod needs root")
    return path


class FifoReader(threading.Thread):
    """Reads a FIFO to its end in the background, as a consumer process would."""

    def __init__(self, path):
        super().__init__(daemon=True)
        self.path, self.data = path, b""
        self.start()

    def run(self):
        with open(self.path, "rb") as stream:
            self.data = stream.read()


@pytest.fixture
def fifo(tmp_path):
    path = tmp_path / "out.fifo"
    os.mkfifo(path)
    return path


def _assert_still_char_device(path):
    assert stat.S_ISCHR(os.lstat(path).st_mode), f"{path} was replaced by a regular file"


def _no_temp_files(directory):
    assert not [p.name for p in Path(directory).iterdir() if p.name.startswith(".imutool-")]


# --- the library function --------------------------------------------------------------------------

def test_regular_file_is_replaced_atomically_and_keeps_its_mode(tmp_path):
    out = tmp_path / "out.bin"
    out.write_bytes(b"old")
    os.chmod(out, 0o640)
    inode = os.stat(out).st_ino
    with atomic_output(out) as stream:
        stream.write(b"new")
        assert out.read_bytes() == b"old"          # not visible before the block ends
    assert out.read_bytes() == b"new"
    assert os.stat(out).st_ino != inode            # a new file renamed into place
    assert stat.S_IMODE(os.stat(out).st_mode) == 0o640
    _no_temp_files(tmp_path)


def test_failed_write_leaves_the_old_content(tmp_path):
    out = tmp_path / "out.bin"
    out.write_bytes(b"old")
    with pytest.raises(ZeroDivisionError):
        with atomic_output(out) as stream:
            stream.write(b"half")
            1 / 0
    assert out.read_bytes() == b"old"
    _no_temp_files(tmp_path)


def test_symlink_stays_a_link_and_its_target_is_replaced(tmp_path):
    (tmp_path / "sub").mkdir()
    target = tmp_path / "sub" / "real.bin"
    target.write_bytes(b"old")
    link = tmp_path / "link.bin"
    link.symlink_to(Path("sub") / "real.bin")      # relative, resolved against the link's directory
    chain = tmp_path / "chain.bin"
    chain.symlink_to(link)
    with atomic_output(chain) as stream:
        stream.write(b"new")
    assert chain.is_symlink() and link.is_symlink()
    assert target.read_bytes() == b"new"
    _no_temp_files(tmp_path)
    _no_temp_files(tmp_path / "sub")


def test_dangling_symlink_creates_its_target(tmp_path):
    link = tmp_path / "link.bin"
    link.symlink_to(tmp_path / "new.bin")
    with atomic_output(link) as stream:
        stream.write(b"x")
    assert link.is_symlink() and (tmp_path / "new.bin").read_bytes() == b"x"


def test_character_device_is_written_through(tmp_path):
    null = _private_device(tmp_path, "null", 3)
    with atomic_output(null) as stream:
        stream.write(b"x" * 100_000)
    _assert_still_char_device(null)
    _no_temp_files(tmp_path)


def test_fifo_gets_every_byte_and_stays_a_fifo(fifo):
    reader = FifoReader(fifo)
    with atomic_output(fifo) as stream:
        stream.write(b"abc" * 100_000)
    reader.join(10)
    assert reader.data == b"abc" * 100_000
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)


def test_disk_full_names_the_output(tmp_path):
    full = _private_device(tmp_path, "full", 7)    # writes fail with ENOSPC, as on a full disk
    with pytest.raises(ImutoolError, match=r"full: cannot write \(No space left on device\)"):
        with atomic_output(full) as stream:
            stream.write(b"x" * 1_000_000)
            stream.flush()


def test_directory_as_output_is_one_error(tmp_path):
    with pytest.raises(ImutoolError, match="is a directory"):
        with atomic_output(tmp_path) as stream:
            stream.write(b"x")


# --- through the command line -----------------------------------------------------------------------


def test_fuse_onto_a_device_node_keeps_the_node(imutool, tmp_path):
    null = _private_device(tmp_path, "null", 3)
    imutool("fuse", FIGURE8, "-o", null, "--format", "csv", check=True)
    _assert_still_char_device(null)
    _no_temp_files(tmp_path)


def test_convert_into_a_fifo_delivers_the_whole_file(imutool, tmp_path, fifo):
    reference = tmp_path / "reference.csv"
    imutool("convert", STATIC_CSV, reference, check=True)
    reader = FifoReader(fifo)
    imutool("convert", STATIC_CSV, fifo, "--format", "csv", check=True)
    reader.join(30)
    assert reader.data == reference.read_bytes()   # the same bytes a regular file gets
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)


def test_fd_link_onto_a_redirected_file_writes_through_it(imutool, tmp_path):
    """-o /proc/self/fd/1 with stdout redirected to a file: the caller's open file gets the bytes (it is
    not replaced behind the shell's back, which would leave the redirection writing to a deleted inode)."""
    reference = tmp_path / "reference.csv"
    imutool("convert", STATIC_CSV, reference, check=True)
    out = tmp_path / "out.csv"
    with open(out, "wb") as stdout:
        inode = os.fstat(stdout.fileno()).st_ino
        proc = subprocess.run(imutool_command() + ["convert", str(STATIC_CSV), "/proc/self/fd/1", "--format",
                                                   "csv"], stdout=stdout, stderr=subprocess.PIPE, timeout=60)
        assert proc.returncode == 0, proc.stderr
    assert out.read_bytes() == reference.read_bytes()
    assert os.stat(out).st_ino == inode


def test_convert_through_a_symlink(imutool, tmp_path):
    target = tmp_path / "real.mcap"
    target.write_bytes(b"old")
    link = tmp_path / "link.mcap"
    link.symlink_to(target)
    imutool("convert", STATIC_CSV, link, check=True)
    assert link.is_symlink()
    assert target.read_bytes().startswith(b"\x89MCAP0\r\n")


def test_calibrate_onto_a_device_node_does_not_merge_or_replace(imutool, tmp_path):
    null = _private_device(tmp_path, "null", 3)     # reading it gives an empty "file": no merge
    imutool("calibrate", "accel", SIX_POSE, "-o", null, check=True)
    _assert_still_char_device(null)


def test_calibrate_through_a_symlink_merges_the_target(imutool, tmp_path):
    target = tmp_path / "cal.yaml"
    imutool("calibrate", "gyro", SAMPLES / "static.csv", "-o", target, check=True)
    link = tmp_path / "link.yaml"
    link.symlink_to(target)
    imutool("calibrate", "accel", SIX_POSE, "-o", link, check=True)
    assert link.is_symlink()
    text = target.read_text()
    assert "gyroscope:" in text and "accelerometer:" in text


def test_disk_full_through_the_cli_is_one_line_naming_the_file(imutool, tmp_path):
    full = _private_device(tmp_path, "full", 7)
    proc = imutool("convert", STATIC_CSV, full, "--format", "csv")
    assert_one_line_error(proc, str(full), "No space left on device")
    proc = imutool("fuse", FIGURE8, "-o", full, "--format", "csv")
    assert_one_line_error(proc, str(full), "No space left on device")


def test_output_into_a_missing_directory_is_one_line(imutool, tmp_path):
    proc = imutool("convert", STATIC_CSV, tmp_path / "no" / "such" / "out.csv")
    assert_one_line_error(proc, "does not exist")


@pytest.fixture
def full_disk(tmp_path):
    """A 64 KiB tmpfs mounted in tmp_path (needs root and mount rights; skips otherwise)."""
    mount = tmp_path / "small"
    mount.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mount)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    yield mount
    subprocess.run(["umount", str(mount)], check=True)


def test_disk_full_on_a_real_file_system_keeps_the_old_file(imutool, full_disk):
    """The temporary file beside the output fills the disk: the error names the output, the old file is
    untouched and no temporary is left."""
    out = full_disk / "out.csv"
    out.write_text("old")
    for args in (("convert", STATIC_CSV, out), ("fuse", FIGURE8, "-o", out),
                 ("simulate", "figure8", "-o", out, "--duration", "60")):
        assert_one_line_error(imutool(*args), f"{out}: cannot write (No space left on device)")
        assert out.read_text() == "old"
        assert sorted(p.name for p in full_disk.iterdir()) == ["out.csv"]


@pytest.mark.parametrize("suffix", [".csv", ".mcap"])
def test_disk_full_while_recording_names_the_file(imutool, tmp_path, full_disk, suffix):
    capture = tmp_path / "capture.txt"
    rows = "".join(f"{i * 0.01:.2f},0.01,-0.02,9.81,0.001,0.002,-0.003,20.5,-3.1,40.2\n" for i in range(20000))
    capture.write_text("time,ax,ay,az,gx,gy,gz,mx,my,mz\n" + rows)
    out = full_disk / ("rec" + suffix)
    assert_one_line_error(imutool("record", "--port", capture, "-o", out),
                          f"{out}: cannot write (No space left on device)")
