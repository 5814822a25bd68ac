"""CSV recordings and orientation series (DESIGN §4), parsed and formatted in C, streamed in chunks.

Recording CSV: header ``time,ax,ay,az,gx,gy,gz[,mx,my,mz][,temperature]`` in s, m/s², rad/s, µT, °C.
A magnetometer sample sits on the row of the IMU sample with the same timestamp; a magnetometer sample
at another time has a row of its own with the IMU columns empty. IMU rows must be in time order (else
an error naming the line); magnetometer samples are sorted by time on reading, because a streaming
writer may put a batch's mag-only rows after that batch's IMU rows. Foreign files in a known dialect
(EuRoC, x-io, phyphox, rostopic echo -p, Sensor Logger, units in the header: ``csv_dialects``) need no
options; others are read through ``ReadOptions.columns`` (imutool name -> header name, or "-" for a
sensor the file lacks: NaN) and unit options. The header is the line before the first data row (preamble
lines before it are skipped and counted); the delimiter (``,`` ``;`` tab or blanks) is sniffed from it.
Blank lines and ``#`` comment lines are ignored. Lines are at most MAX_LINE bytes, so a read holds at
most two CHUNKs of text.

Orientation CSV: ``time,qw,qx,qy,qz,roll,pitch,yaw``: body→earth quaternion, angles in degrees
(yaw-pitch-roll). The file does not name its earth frame (the header is the first line, so PlotJuggler,
pandas and spreadsheets read it as is); a ``# frame: enu`` comment line, if present, is honoured on reading.
"""

from __future__ import annotations

import csv as _pycsv
import os
import queue
import re
import threading
import warnings
from functools import partial

import numpy as np

from imutool import parallel, units
from imutool.errors import ImutoolError
from imutool.fileio import InPlaceWriter, atomic_output, open_input
from imutool.formats import _csvformat
from imutool.formats.csv_dialects import (SAMPLES, TRIPLES, Dialect, preamble_rate, recognise,
                                          recognise_headerless)
from imutool.orientation import Orientation
from imutool.recording import Recording

#: The native recording columns, in file order, and their position in the parsed block.
NAMES = ("time", "ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz", "temperature")
_T, _ACC, _GYR, _MAG, _TEMP, _NS = 0, slice(1, 4), slice(4, 7), slice(7, 10), 10, 11
#: What a recording CSV's columns may be mapped to: NAMES and ``time_ns``, nanoseconds added to ``time``
#: (a ROS 2 stamp's sec + nanosec).
READ_NAMES = NAMES + ("time_ns",)
ORIENTATION_NAMES = ("time", "qw", "qx", "qy", "qz", "roll", "pitch", "yaw")

CHUNK = 1 << 22            # bytes read per step
MAX_LINE = 1 << 16         # longest line accepted (bytes): memory stays within two chunks
PREAMBLE_MAX = 50          # lines before the header that may be skipped as a preamble
WRITE_BLOCK = 1 << 15      # rows formatted per step (a job of a writer thread)
WRITE_THREADS = min(4, os.cpu_count() or 1)   # threads formatting blocks
PARSE_THREADS = min(4, os.cpu_count() or 1)   # threads parsing chunks
SHORTEST = -1              # format spec: shortest repr that reads back to the same double
_ORIENTATION_SPECS = [SHORTEST, 9, 9, 9, 9, 6, 6, 6]
_EMPTY_BITS = np.uint64(0x7FF8DEAD00000000)  # the NaN the C parser puts in an empty field
_EMPTY = np.array(_EMPTY_BITS).view(np.float64)[()]
_DELIMITERS = (",", ";", "\t")


class SkippedRowsWarning(UserWarning):
    """Rows that did not parse were skipped (``skip_bad_rows``); the count is in ``meta['skipped_rows']``."""


class TruncatedLineWarning(UserWarning):
    """The file ended inside a row (no final newline, too few fields): that row was dropped."""


# --------------------------------------------------------------------------- reading

def _name(source) -> str:
    if hasattr(source, "read"):   # an open stream (a named pipe)
        return str(getattr(source, "name", "<stream>"))
    return "<stdin>" if str(source) == "-" else str(source)


class _Lines:
    """Complete lines of a binary stream, in chunks, with the 1-based number of each chunk's first line.

    No line may be longer than MAX_LINE bytes, so memory stays within two chunks whatever the input."""

    def __init__(self, stream, name: str):
        self.stream, self.name = stream, name
        self.carry = b""
        self.line = 1   # number of the next line to be handed out

    def readline(self) -> bytes | None:
        """The next line without its newline (None at the end)."""
        while b"\n" not in self.carry:
            self._check_length(self.carry)
            more = self.stream.read(CHUNK)
            if not more:
                if not self.carry:
                    return None
                line, self.carry = self.carry, b""
                self.line += 1
                return line
            self.carry += more
        line, self.carry = self.carry.split(b"\n", 1)
        self._check_length(line)
        self.line += 1
        return line

    def push_back(self, lines: list[bytes]) -> None:
        """Hand ``lines`` (the last ones read, in order) out again."""
        if lines:
            self.carry = b"\n".join(lines) + b"\n" + self.carry
            self.line -= len(lines)

    def _check_length(self, line: bytes, number: int | None = None) -> None:
        if len(line) > MAX_LINE:
            hint = (" (carriage returns inside: a file with old Mac CR line ends? convert it with tr '\\r' '\\n')"
                    if b"\r" in line[:MAX_LINE] else "")
            raise ImutoolError(f"{self.name} line {number or self.line}: line longer than {MAX_LINE // 1024} KiB"
                               f"{hint}")

    def chunks(self):
        """Yield (bytes of complete lines, the number of its first line, its count of newlines, False);
        a last line without newline comes on its own, flagged True."""
        while True:
            more = self.stream.read(CHUNK)
            if not more:
                data = self.carry
                cut = data.rfind(b"\n") + 1
                if cut:
                    yield data[:cut], self.line, data.count(b"\n", 0, cut), False
                    self.line += data.count(b"\n", 0, cut)
                if data[cut:].strip():
                    self._check_length(data[cut:])
                    yield data[cut:], self.line, 0, True
                return
            cut = more.rfind(b"\n")
            if cut >= 0:
                block = b"".join((self.carry, memoryview(more)[:cut + 1]))     # one copy of the chunk
                self.carry = more[cut + 1:]
            else:
                data = self.carry + more      # the carry may hold lines pushed back
                cut = data.rfind(b"\n")
                if cut < 0:
                    self._check_length(data)
                    self.carry = data
                    continue
                block, self.carry = data[:cut + 1], data[cut + 1:]
            newlines = block.count(b"\n")
            self._check_length(self.carry, self.line + newlines)
            yield block, self.line, newlines, False
            self.line += newlines


def _split_header(text: str) -> tuple[str, list[str]]:
    counts = {d: text.count(d) for d in _DELIMITERS}
    delimiter = max(counts, key=counts.get) if max(counts.values()) else " "
    return _split_fields(text, delimiter)


def _looks_numeric(fields: list[str]) -> bool:
    try:
        float(fields[0].replace(",", ".") if fields else "")
        return True
    except ValueError:
        return False


def _is_data(text: str) -> bool:
    """Whether a (stripped, non-comment) line is a data row: its first field is a number."""
    first = re.split(r"[,;\t ]", text, maxsplit=1)[0].strip().strip('"')
    return _looks_numeric([first])


class _Header:
    """Where a CSV's header is: its line number and text (None: no header), the preamble lines before it
    (skipped, counted) and the ``#`` comment lines, found by reading up to the first data row.

    The header is the last line before the first data row (a ``#`` line too, when it has as many fields as
    that row: EuRoC's ``#timestamp [ns],…``); the lines before it are the preamble. Without a data row in the
    first PREAMBLE_MAX lines, the first line that is not a comment is the header. The lines after the header
    are handed back to ``reader``."""

    def __init__(self, reader: _Lines, no_header: bool = False):
        first_line = reader.line
        raws, seen, self.data_text = [], [], None   # seen: (line number, text, lines read) of non-blank lines
        while len(seen) <= PREAMBLE_MAX:
            raw = reader.readline()
            if raw is None:
                break
            raws.append(raw)
            text = raw.decode("utf-8-sig" if reader.line == 2 else "utf-8", errors="replace").strip()
            if text and not text.startswith("#") and _is_data(text):
                self.data_text = text
                break
            if text:
                seen.append((reader.line - 1, text, len(raws)))
        if not seen and self.data_text is None:
            raise ImutoolError(f"{reader.name}: empty file (no header row)" if reader.line <= first_line + 1
                               else f"{reader.name}: no header row")
        chosen = None if no_header else self._choose(seen)
        if chosen is None and self.data_text is None:   # comment lines only, or a preamble without data
            raise ImutoolError(f"{reader.name}: no data rows" if no_header else f"{reader.name}: no header row")
        self.line, self.text = (chosen[0], chosen[1].lstrip("#").strip()) if chosen else (None, None)
        self.preamble = [t for n, t, _ in seen if not t.startswith("#") and (not chosen or n < chosen[0])]
        self.comments = [t for n, t, _ in seen if t.startswith("#") and (not chosen or n != chosen[0])]
        reader.push_back(raws[chosen[2]:] if chosen else raws[-1:] if self.data_text is not None else [])

    def _choose(self, seen):
        """The header among the non-blank lines ``seen`` before the first data row (None: there is none)."""
        lines = [line for line in seen if not line[1].startswith("#")]
        if self.data_text is None:
            return lines[0] if lines else None
        last = seen[-1] if seen else None
        if last and last[1].startswith("#") and not self._fits(last[1], self.data_text):
            return lines[-1] if lines else None
        return last

    @staticmethod
    def _fits(comment: str, data: str) -> bool:
        delimiter, fields = _split_fields(comment.lstrip("#"))
        return len(fields) > 1 and len(fields) == len(_split_fields(data, delimiter)[1])


def _split_fields(text: str, delimiter: str | None = None) -> tuple[str, list[str]]:
    """(delimiter, fields) of a line, quotes removed; the delimiter is sniffed unless given."""
    if delimiter is None:
        return _split_header(text)
    if delimiter == " ":
        return delimiter, text.split()
    try:
        return delimiter, [f.strip() for f in next(_pycsv.reader([text], delimiter=delimiter))]
    except _pycsv.Error:   # a CR or NUL inside: split plainly (the header check names a CR)
        return delimiter, [f.strip().strip('"') for f in text.split(delimiter)]


def _column_map(fields, wanted, columns, name, line, optional=(), groups=()):
    """colmap[i] = output index of file field i (or -1), from imutool names ``wanted`` and the map ``columns``.

    Names in ``optional`` may be absent; of each group in ``groups`` all or none must be there, and at least
    one group must be (a recording needs a sensor). A name mapped explicitly must be in the header."""
    unknown = sorted(set(columns) - set(wanted))
    if unknown:
        raise ImutoolError(f"--columns: unknown name(s) {', '.join(unknown)} (choose from {', '.join(wanted)})")
    lookup = {f.lower(): i for i, f in reversed(list(enumerate(fields)))}
    colmap = [-1] * len(fields)
    found, missing = set(), {}   # missing: imutool name -> how to name it in the error
    for out, key in enumerate(wanted):
        header_name = columns.get(key, key)
        if header_name == "-":   # "not in this file": the values stay NaN
            continue
        index = lookup.get(header_name.lower())
        if index is None:
            missing[key] = key if header_name == key else f"{header_name} (for {key})"
            continue
        if colmap[index] >= 0:
            raise ImutoolError(f"--columns: {fields[index]!r} is mapped to both {wanted[colmap[index]]} and {key}")
        colmap[index] = out
        found.add(key)
    needed = {key for key in missing if key not in optional or key in columns}
    for group in groups:
        if found & set(group):
            needed |= set(group) - found
    if groups and not any(set(group) <= found for group in groups) and not needed:
        needed = set(wanted[:7]) - found - {k for k, v in columns.items() if v == "-"}
    missing = [missing[key] for key in wanted if key in needed]
    if missing:
        kind = ""
        if set(ORIENTATION_NAMES[:5]) <= {f.lower() for f in fields} and "qw" not in wanted:
            kind = "; this is an orientation CSV, not a recording"
        elif groups and not columns:
            kind = "; map them with --columns (see docs/csv.md for the dialects read without it)"
        raise ImutoolError(f"{name} line {line}: header lacks column(s) {', '.join(missing)} "
                           f"(found: {_shown(fields)}){kind}")
    return colmap, found


def _shown(fields: list[str], limit: int = 16) -> str:
    """Header names for an error message: printable, at most ``limit`` of them."""
    names = [f if f.isprintable() and len(f) <= 40 else repr(f[:40]) for f in fields[:limit]]
    return ", ".join(names + (["…"] if len(fields) > limit else [])) or "nothing"


_REASONS = {3: "line longer than {limit} KiB",
            4: "column {column!r}: infinite value {token!r} (out of range for a double)"}


def _parse_block(data, first_line, capacity, colmap, nout, delimiter, skip, name, header):
    """Parse one chunk of at most ``capacity`` rows; returns (values (k, nout), line numbers (k,), skipped)."""
    values = np.empty((capacity, nout))
    lines = np.empty(capacity, dtype=np.int64)
    rows, skipped, bad = _csvformat.parse(data, values, lines, colmap, nout, ord(delimiter), skip, MAX_LINE)
    if bad is not None and (not skip or bad[3] == 3):
        line, field, token, reason = bad
        where = f"{name} line {first_line + line}"
        token = token.decode("utf-8", errors="replace")
        if reason == 0:
            raise ImutoolError(f"{where}: column {header[field]!r}: {token[:60]!r} is not a number")
        if reason == 1:
            raise ImutoolError(f"{where}: row has {field} field(s), the header has {len(header)}")
        if reason == 2:
            raise ImutoolError(f"{where}: row has more fields than the header ({len(header)})")
        raise ImutoolError(f"{where}: " + _REASONS[reason].format(limit=MAX_LINE // 1024, column=header[field],
                                                                    token=token[:60]))
    return values[:rows], lines[:rows] + first_line, skipped


class _Table:
    """A CSV file being read: its header (delimiter, fields, column map, dialect) and its rows, chunk by chunk.

    ``dialects``: recognise the header's dialect (csv_dialects) and use its column map and units, with
    ``columns`` on top; ``no_header``: the file has none, its fields are named by position ("1", "2", …)."""

    def __init__(self, stream, name, wanted, columns, optional=(), groups=(), dialects=False, no_header=False):
        self.name, self.wanted = name, wanted
        self.reader = _Lines(stream, name)
        header = _Header(self.reader, no_header)
        self.comments, self.preamble, self.header_line = header.comments, header.preamble, header.line
        self.dialect = None
        if header.text is None:
            self.delimiter, first = _split_fields(header.data_text or "")
            self.fields = [str(i + 1) for i in range(len(first))]
            self.header_line = self.reader.line - 1
            self.dialect = recognise_headerless(first) if dialects and not columns else None
            if self.dialect is None and not no_header:
                raise ImutoolError(f"{name} line {self.reader.line}: no header row (found numbers: "
                                   f"{_shown([header.data_text[:60]])}); for a file without header give "
                                   f"--no-header and positional --columns, e.g. mx=1,my=2,mz=3")
            if self.dialect is None and not columns:
                raise ImutoolError(f"{name}: --no-header needs positional --columns, e.g. mx=1,my=2,mz=3")
            self.dialect = self.dialect or Dialect("no header (positional columns)")
        else:
            if "\r" in header.text:
                raise ImutoolError(f"{name} line {header.line}: the header contains a carriage return (CR) inside "
                                   f"the line: old Mac CR line ends? convert them with tr '\\r' '\\n'")
            self.delimiter, self.fields = _split_header(header.text)
            if dialects:
                try:
                    self.dialect = recognise(self.fields, name, strict=not columns)
                except ImutoolError as exc:
                    raise ImutoolError(f"{name} line {header.line}: {exc}") from None
        mapping = dict(self.dialect.columns) if self.dialect else {}
        mapping.update(columns)
        self.colmap, self.found = _column_map(self.fields, wanted, mapping, name, self.header_line, optional,
                                              groups)
        self.rows = 0

    def blocks(self, skip: bool):
        """Yield (values (k, len(wanted)) with EMPTY for empty fields, 1-based line numbers (k,), skipped); the
        chunks are parsed in up to PARSE_THREADS threads a few ahead (the C parser releases the GIL), in order."""
        def job(data, first, newlines, unterminated):
            fields = self._cut_off(data) if unterminated else None
            if fields is not None:
                return first, fields
            return _parse_block(data, first, newlines + 1, self.colmap, len(self.wanted), self.delimiter, skip,
                                self.name, self.fields)

        def jobs():
            try:
                for chunk in self.reader.chunks():
                    yield partial(job, *chunk)
            except (ImutoolError, OSError) as exc:   # a line too long: raised after the chunks before it
                yield partial(_reraise, exc)

        for parsed in _in_order(jobs(), PARSE_THREADS):
            if len(parsed) == 2:
                number, fields = parsed
                warnings.warn(f"{self.name} line {number}: dropped an incomplete last line ({fields} of "
                              f"{len(self.fields)} fields; was the writer killed?)", TruncatedLineWarning, stacklevel=3)
                continue
            values, lines, skipped = parsed
            self.rows += len(values) + skipped
            yield values, lines, skipped
        if not self.rows:
            raise ImutoolError(f"{self.name}: no data rows after the header (line {self.header_line})")

    def _cut_off(self, line: bytes) -> int | None:
        """The number of fields of the unterminated last line when it has too few: a writer killed mid-row."""
        out, lines = np.empty((1, len(self.wanted))), np.empty(1, dtype=np.int64)
        _, _, bad = _csvformat.parse(line, out, lines, self.colmap, len(self.wanted), ord(self.delimiter), False,
                                     MAX_LINE)
        return bad[1] if bad is not None and bad[3] == 1 else None


def _reraise(exc):
    raise exc


def _is_empty(values) -> np.ndarray:
    return values.view(np.uint64) == _EMPTY_BITS


def _check_rows(values, lines, found, name, skip, empty=None):
    """Rows a reader must refuse: empty time, no values, a partial magnetometer triple (``empty``: the
    values' _is_empty). Returns keep mask."""
    empty = _is_empty(values) if empty is None else empty
    problems = [(empty[:, _T], "column 'time' is empty")]
    problems.append((empty[:, 1:_NS].all(axis=1), "row has a time but no values"))
    if "mx" in found:
        partial = empty[:, _MAG].any(axis=1) & ~empty[:, _MAG].all(axis=1)
        problems.append((partial, "magnetometer columns mx,my,mz must be all set or all empty"))
    keep = np.ones(len(values), dtype=bool)
    for bad, message in problems:
        if bad.any():
            if not skip:
                raise ImutoolError(f"{name} line {lines[np.flatnonzero(bad)[0]]}: {message}")
            keep &= ~bad
    return keep


class _Monotonic:
    """Checks, chunk by chunk, that a time column never goes backwards (naming file and line);
    with ``strict=False`` it only notes that it did (``self.sorted`` False)."""

    def __init__(self, name: str, what: str = "", strict: bool = True):
        self.name, self.what, self.strict = name, what, strict
        self.last_time, self.last_line = None, None
        self.sorted = True

    def check(self, time: np.ndarray, lines: np.ndarray) -> None:
        if not len(time):
            return
        bad = np.flatnonzero(~np.isfinite(time))
        if bad.size:
            raise ImutoolError(f"{self.name} line {lines[bad[0]]}: {self.what}time is not finite")
        if not self.strict:
            if (self.last_time is not None and time[0] < self.last_time) or (np.diff(time) < 0).any():
                self.sorted = False
            self.last_time = max(time.max(), self.last_time if self.last_time is not None else -np.inf)
            return
        if self.last_time is not None:
            time, lines = np.concatenate([[self.last_time], time]), np.concatenate([[self.last_line], lines])
        back = np.flatnonzero(np.diff(time) < 0)
        if back.size:
            i = back[0] + 1
            raise ImutoolError(f"{self.name} line {lines[i]}: {self.what}time goes backwards "
                               f"({time[i - 1]:.9g} -> {time[i]:.9g}, line {lines[i - 1]})")
        self.last_time, self.last_line = time[-1], lines[-1]


def read(source, options=None) -> Recording:
    """Read a recording CSV (path or '-' for stdin) into SI units (see the module docstring).

    The file is parsed in chunks of CHUNK bytes, so memory holds the parsed arrays, not the text.
    The header's dialect (csv_dialects) gives the column map and units where ``options`` do not; a file
    without a time column is timed by ``options.rate`` (or a preamble ``Fs,50``), else is an error unless
    ``options.require_time`` is False (then the time is the sample number). With ``options.skip_bad_rows``
    rows that do not parse are dropped, counted in ``meta['skipped_rows']`` and reported once through
    :class:`SkippedRowsWarning`; without it the first bad row is an :class:`ImutoolError` naming the file,
    line and column.
    """
    from imutool.formats import ReadOptions
    options = options or ReadOptions()
    name = _name(source)
    with open_input(source) as stream:
        table, scale, raw_units, time_note, clock = open_table(stream, name, options)
        data, skipped = _collect(table, options.skip_bad_rows, clock)
    if not len(data["time"]) and not len(data["mag_time"]):
        raise ImutoolError(f"{name}: no samples (all {skipped} data rows were bad)")
    meta = table_meta(table, options, raw_units, time_note, skipped)
    has_mag = "mx" in table.found
    try:
        return Recording(_scaled(data["time"], scale["time"]), _scaled(data["acc"], scale["acc"]),
                         _scaled(data["gyr"], scale["gyr"]),
                         _scaled(data["mag"], scale["mag"]) if has_mag else None,
                         _scaled(data["mag_time"], scale["time"]) if has_mag else None,
                         data["temperature"] if "temperature" in table.found else None, meta)
    except ImutoolError as exc:
        raise ImutoolError(f"{name}: {exc}") from None


def open_table(stream, name: str, options) -> tuple:
    """The recording CSV ``stream`` with its header read: (table, scale factors to SI by quantity, the
    file's units, a note on where time comes from, the clock of its time column)."""
    table = _Table(stream, name, READ_NAMES, options.columns, optional=READ_NAMES,
                   groups=tuple(TRIPLES.values()), dialects=True, no_header=options.no_header)
    raw_units = _units(options, table.dialect)
    scale = {key: units.factor(key, raw_units[key]) for key in ("acc", "gyr", "mag")}
    scale["time"], time_note = _timing(table, options, raw_units["time"])
    clock = _Clock(table.found, raw_units["time"] == SAMPLES, 1e-9 / scale["time"])
    return table, scale, raw_units, time_note, clock


def table_meta(table, options, raw_units: dict, time_note, skipped: int) -> dict:
    """``Recording.meta`` of a CSV read (and the skipped-rows warning, once)."""
    meta = {"raw_units": raw_units, "csv": {"delimiter": table.delimiter, "header": table.fields}}
    if table.dialect is not None:
        meta["csv"]["dialect"] = table.dialect.name
    if table.preamble:
        meta["csv"]["preamble"] = table.preamble[:10]
        meta["csv"]["preamble_lines"] = len(table.preamble)
    if time_note:
        meta["csv"]["time"] = time_note
    if options.columns:
        meta["csv"]["columns"] = dict(options.columns)
    if options.skip_bad_rows:
        meta["skipped_rows"] = skipped
        if skipped:
            warnings.warn(f"{table.name}: skipped {skipped} bad row(s)", SkippedRowsWarning, stacklevel=3)
    return meta


#: ``meta['csv']['time']`` of a file read without time and rate: the time is the sample number, not seconds.
SAMPLE_NUMBERS = "sample numbers (no time column, no rate)"


def _units(options, dialect) -> dict:
    """The unit of each quantity: an option changed from its SI default, else the dialect's, else SI."""
    defaults = type(options)()
    chosen = {}
    for key in ("time", "acc", "gyr", "mag"):
        given = getattr(options, f"{key}_unit")
        unchanged = given == getattr(defaults, f"{key}_unit")
        chosen[key] = dialect.units.get(key, given) if dialect is not None and unchanged else given
    return chosen


def _timing(table: "_Table", options, time_unit: str) -> tuple[float, str | None]:
    """(factor from the file's time values, or sample numbers, to seconds; a note on where time came from)."""
    rate, source = options.rate, f"--rate {options.rate:g} Hz" if options.rate else None
    if rate is None and table.preamble:
        rate = preamble_rate(table.preamble)
        source = f"the preamble's rate ({rate:g} Hz)" if rate else None
    if rate is not None and not (0 < rate < 1e9):
        raise ImutoolError(f"--rate: {rate:g} Hz is not a sample rate")
    if "time" in table.found:
        if time_unit != SAMPLES:
            return units.factor("time", time_unit), None
        column = table.fields[table.colmap.index(0)]
        if rate is None:
            raise ImutoolError(f"{table.name}: column {column!r} counts samples: give the sample rate with --rate HZ")
        return 1.0 / rate, f"{column!r} / {source}"
    if rate is not None:
        return 1.0 / rate, f"row number / {source}"
    if options.require_time:
        raise ImutoolError(f"{table.name} line {table.header_line}: no time column (found: {_shown(table.fields)}): "
                           f"give the sample rate with --rate HZ, or --columns time=NAME")
    return 1.0, SAMPLE_NUMBERS


class _Clock:
    """The time column of each parsed block, in file units: the row number (from 0) for a file without
    time column; ``time_ns`` (nanoseconds, ``ns_unit`` = 1 ns in the time column's unit) added; a sample
    counter (``counter``: x-IMU's 16-bit packet number) unwrapped where it falls back past its top."""

    COUNTER_WRAP = 1 << 16

    def __init__(self, found, counter: bool, ns_unit: float):
        self.index, self.ns, self.counter, self.ns_unit = "time" not in found, "time_ns" in found, counter, ns_unit
        self.rows, self.wraps, self.last = 0, 0, None

    def fill(self, values) -> None:
        """Before the row checks: number the rows of a file without time column."""
        if self.index:
            values[:, _T] = np.arange(self.rows, self.rows + len(values))
            self.rows += len(values)

    def correct(self, values) -> None:
        """After the row checks (NaN for empty fields): nanoseconds added, a counter unwrapped."""
        time = values[:, _T]
        if self.ns:
            time += values[:, _NS] * self.ns_unit
        if self.counter and len(time):
            previous = np.concatenate([[time[0] if self.last is None else self.last], time[:-1]])
            wraps = self.wraps + np.cumsum(time - previous < -self.COUNTER_WRAP / 2)
            self.last, self.wraps = time[-1], int(wraps[-1])
            time += wraps * float(self.COUNTER_WRAP)


def _collect(table: "_Table", skip: bool, clock: _Clock) -> tuple[dict, int]:
    """All blocks of ``table`` split into IMU samples (rows with an IMU value or a temperature) and
    magnetometer samples (rows with mx,my,mz), in file units with the time made by ``clock``; returns
    (arrays by name, skipped rows)."""
    parts = {key: [] for key in ("time", "acc", "gyr", "temperature", "mag_time", "mag")}
    mag_order = _Monotonic(table.name, "magnetometer ", strict=False)
    skipped = 0
    for imu, mag, n in split_blocks(table, skip, clock, mag_order):
        skipped += n
        for key, value in {**imu, **mag}.items():
            parts[key].append(value)
    data = {key: _join(pieces, 3 if key in ("acc", "gyr", "mag") else None) for key, pieces in parts.items()}
    if not mag_order.sorted:   # mag-only rows written after later IMU rows: put the samples in time order
        order = np.argsort(data["mag_time"], kind="stable")
        data["mag_time"], data["mag"] = data["mag_time"][order], data["mag"][order]
    return data, skipped


def split_blocks(table: "_Table", skip: bool, clock: _Clock, mag_order: "_Monotonic"):
    """Each parsed block of ``table`` as (IMU arrays by name, magnetometer arrays by name, rows skipped), in
    file units, compact; IMU rows are checked to be in time order, ``mag_order`` notes whether the
    magnetometer's are."""
    imu_order = _Monotonic(table.name)
    for values, lines, n in table.blocks(skip):
        clock.fill(values)
        empty = _is_empty(values)
        keep = _check_rows(values, lines, table.found, table.name, skip, empty)
        if not keep.all():
            n += int((~keep).sum())
            values, lines, empty = values[keep], lines[keep], empty[keep]
        if empty.any():
            values[empty] = np.nan
        clock.correct(values)
        imu = ~empty[:, 1:7].all(axis=1) | ~empty[:, _TEMP]
        block, imu = (values, slice(None)) if imu.all() else (values[imu], imu)    # every row: no copy
        imu_order.check(block[:, _T], lines[imu])
        imu_part, mag_part = {}, {}
        for key, columns in (("time", _T), ("acc", _ACC), ("gyr", _GYR), ("temperature", _TEMP)):
            if key != "temperature" or "temperature" in table.found:
                imu_part[key] = np.ascontiguousarray(block[:, columns])  # compact: the block can go
        if "mx" in table.found:
            has_mag = ~empty[:, _MAG].all(axis=1)
            block, has_mag = (values, slice(None)) if has_mag.all() else (values[has_mag], has_mag)
            mag_order.check(block[:, _T], lines[has_mag])
            mag_part["mag_time"] = np.ascontiguousarray(block[:, _T])
            mag_part["mag"] = np.ascontiguousarray(block[:, _MAG])
        yield imu_part, mag_part, n


def _join(pieces, columns):
    if not pieces:
        return np.empty((0, columns) if columns else 0)
    return np.concatenate(pieces) if len(pieces) > 1 else np.ascontiguousarray(pieces[0])


def _scaled(values: np.ndarray, factor: float) -> np.ndarray:
    """values × factor in place; 1/10^k factors divide by 10^k, so that 7 ms is exactly the double 0.007."""
    divisor = round(1.0 / factor)
    if factor < 1.0 and abs(divisor * factor - 1.0) < 1e-15:
        values /= divisor
    elif factor != 1.0:
        values *= factor
    return values


def read_orientation(source) -> Orientation:
    """Read an orientation CSV (``time,qw,qx,qy,qz[,roll,pitch,yaw]``, optional ``# frame: X`` line)."""
    name = _name(source)
    order, times, quats = _Monotonic(name), [], []
    with open_input(source) as stream:
        table = _Table(stream, name, ORIENTATION_NAMES[:5], {})
        for values, lines, _ in table.blocks(False):
            empty = np.argwhere(_is_empty(values))
            if empty.size:
                row, column = empty[0]
                raise ImutoolError(f"{name} line {lines[row]}: column {ORIENTATION_NAMES[column]!r} is empty")
            order.check(values[:, 0], lines)
            times.append(values[:, 0])
            quats.append(values[:, 1:5])
    frame = "ned"
    for comment in table.comments:
        key, _, value = comment.lstrip("#").partition(":")
        if key.strip().lower() == "frame":
            frame = value.strip().lower()
    try:
        return Orientation(_join(times, None), _join(quats, 4), frame)
    except ImutoolError as exc:
        raise ImutoolError(f"{name}: {exc}") from None


# --------------------------------------------------------------------------- writing

def _write_blocks(stream, header: str, jobs) -> None:
    """The header, then the text of each job in order: ``job(buffers)`` formats its block with
    ``buffers.format``. Jobs run in threads, a few ahead of the writes (the C formatter and numpy release
    the GIL, so blocks are formatted on every core)."""
    stream.write(header.encode() + b"\n")
    buffers = _Buffers()
    for text in _in_order(partial(job, buffers) for job in jobs):
        stream.write(text)
        buffers.release(text)


class _Buffers:
    """Output buffers reused from block to block: formatting into memory already touched, instead of a
    fresh bytes object per block, spares the page faults (~100 MB of them per 1 M orientation rows)."""

    def __init__(self):
        self._free = queue.SimpleQueue()

    def format(self, table: np.ndarray, specs) -> memoryview:
        """The CSV lines of ``table`` (rows, columns) in a free buffer; ``release`` it once written."""
        need = table.size * (_csvformat.MAX_FIELD + 1) + 1
        try:
            buffer = self._free.get_nowait()
        except queue.Empty:
            buffer = bytearray(need)
        if len(buffer) < need:
            buffer = bytearray(need)
        return memoryview(buffer)[:_csvformat.format_rows(table, table.shape[1], specs, ord(","), buffer)]

    def release(self, text: memoryview) -> None:
        buffer = text.obj
        text.release()
        self._free.put(buffer)


def _in_order(jobs, threads: int | None = None):
    """job() of each job, computed by up to ``threads`` (WRITE_THREADS) threads at most 2 per thread ahead, in
    order."""
    jobs = iter(jobs)
    first = next(jobs, None)
    if first is None:
        return
    second = next(jobs, None)
    workers = parallel.threads(threads or WRITE_THREADS)
    if second is None or workers < 2:
        yield first()
        if second is not None:
            yield second()
            yield from (job() for job in jobs)
        return
    from concurrent.futures import ThreadPoolExecutor
    from itertools import chain

    pool = ThreadPoolExecutor(workers)
    try:
        pending = []
        for job in chain((first, second), jobs):
            pending.append(pool.submit(job))
            while pending and (len(pending) > 2 * workers or pending[0].done()):
                yield pending.pop(0).result()   # written as soon as done: the next job may wait for its rows
        for future in pending:
            yield future.result()
    finally:
        pool.shutdown(cancel_futures=True)


def _formatted(block: np.ndarray, specs):
    return lambda buffers: buffers.format(block, specs)


def _columns(recording: Recording) -> list[str]:
    names = list(NAMES[:7])
    if recording.mag is not None:
        names += ["mx", "my", "mz"]
    if recording.temperature is not None:
        names.append("temperature")
    return names


def _recording_blocks(recording: Recording, width: int):
    """The recording as blocks of CSV rows: IMU rows (carrying the mag sample of the same time, if any)
    and, for magnetometer samples at other times, mag-only rows after the IMU rows of equal or earlier time."""
    n, time = len(recording.time), recording.time
    mag_time = recording.mag_time if recording.mag is not None else np.empty(0)
    mag = recording.mag if recording.mag is not None else np.empty((0, 3))
    j = np.searchsorted(mag_time, time, side="left")
    match = j < len(mag_time)
    match[match] = mag_time[j[match]] == time[match]
    rows = np.flatnonzero(match)
    mags, first = np.unique(j[rows], return_index=True)   # one mag sample per IMU row, the first at that time
    rows = rows[first]
    alone = np.ones(len(mag_time), dtype=bool)
    alone[mags] = False
    extra = np.flatnonzero(alone)
    is_extra = np.zeros(n + len(extra), dtype=bool)
    is_extra[np.searchsorted(time, mag_time[extra], side="right") + np.arange(len(extra))] = True
    imu_before = np.concatenate([[0], np.cumsum(~is_extra)])   # IMU rows before each output row
    mag_row = np.full(n, -1)
    mag_row[rows] = mags
    for start in range(0, len(is_extra), WRITE_BLOCK):
        stop = min(start + WRITE_BLOCK, len(is_extra))
        i0, i1 = imu_before[start], imu_before[stop]
        block = np.full((stop - start, width), _EMPTY)
        imu = block if i1 - i0 == stop - start else block[~is_extra[start:stop]]
        imu[:, 0], imu[:, 1:4], imu[:, 4:7] = time[i0:i1], recording.acc[i0:i1], recording.gyr[i0:i1]
        if recording.temperature is not None:
            imu[:, -1] = recording.temperature[i0:i1]
        if len(mag_time):
            held = mag_row[i0:i1]
            present = held >= 0
            imu[present, 7:10] = mag[held[present]]
        if imu is not block:
            block[~is_extra[start:stop]] = imu
            alone_rows = extra[(start - i0):(stop - i1)]  # extras before this block: start - i0
            block[is_extra[start:stop], 0] = mag_time[alone_rows]
            block[is_extra[start:stop], 7:10] = mag[alone_rows]
        yield block


def write(recording: Recording, dest, calibration=None) -> None:
    """Write ``recording`` as a recording CSV to ``dest`` ('-' = stdout); atomic for files.

    Numbers are written with the shortest decimal that reads back to the same double (≤ 17 digits);
    a NaN value of an IMU sample is written ``nan`` (an empty field means "no value on this row").
    ``recording.meta`` and ``calibration`` have no place in a CSV and are not written (use MCAP).
    """
    names = _columns(recording)
    with atomic_output(dest, "wb") as stream:
        specs = [SHORTEST] * len(names)
        _write_blocks(stream, ",".join(names),
                      (_formatted(block, specs) for block in _recording_blocks(recording, len(names))))


def write_orientation(orientation: Orientation, dest, ready=None) -> None:
    """Write the ``time,qw,qx,qy,qz,roll,pitch,yaw`` header and rows (quaternion to 1e-9, angles to
    1e-6 degrees, time exact) to ``dest`` ('-' = stdout); atomic for files.

    ``ready``: while ``orientation`` is still being computed, an iterator of the number of its leading rows
    that are final (``fusion.Run``); each block is written as soon as its rows are (None: all rows are)."""
    blocks = _final_blocks(len(orientation), ready)
    with atomic_output(dest, "wb") as stream:
        _write_blocks(stream, ",".join(ORIENTATION_NAMES),
                      (_orientation_rows(orientation, a, b) for a, b in blocks))


def _final_blocks(n: int, ready=None):
    """(start, stop) of the WRITE_BLOCK-row blocks of n rows, each once ``ready`` (an iterator of final row
    counts, None: all final) has reached its stop; ``ready`` is run to its end."""
    done, ready = (n, iter(())) if ready is None else (0, iter(ready))
    for start in range(0, n, WRITE_BLOCK):
        stop = min(start + WRITE_BLOCK, n)
        while done < stop:
            done = next(ready, None)
            if done is None:
                raise RuntimeError(f"orientation rows ended at {start} of {n}")
        yield start, stop
    for _ in ready:
        pass


def _orientation_rows(orientation: Orientation, start: int, stop: int):
    """The job formatting rows start:stop of an orientation CSV."""
    return _orientation_job(orientation.time[start:stop], orientation.quat[start:stop])


def _orientation_job(time: np.ndarray, quat: np.ndarray):
    """The job formatting the orientation rows ``time`` (k,), ``quat`` (k, 4) (Euler angles computed in the job)."""
    def job(buffers):
        table = np.empty((len(quat), 8))
        table[:, 0], table[:, 1:5] = time, quat
        table[:, 5:8] = _euler_deg(quat)
        return buffers.format(table, _ORIENTATION_SPECS)
    return job


def write_orientation_blocks(blocks, dest) -> None:
    """:func:`write_orientation` of an orientation given as (time (k,), quat (k, 4)) blocks, as they come
    (fusion.stream); the same bytes."""
    with atomic_output(dest, "wb") as stream:
        _write_blocks(stream, ",".join(ORIENTATION_NAMES), (_orientation_job(time, quat) for time, quat in blocks))


def write_blocks(blocks, dest, mag: bool, temperature: bool) -> None:
    """:func:`write` of a recording given as Recording blocks (formats.stream; ``mag`` / ``temperature``: the
    whole recording has them), each written as it comes; the same bytes as the whole recording's."""
    names = list(NAMES[:7]) + (["mx", "my", "mz"] if mag else []) + (["temperature"] if temperature else [])
    specs = [SHORTEST] * len(names)
    with atomic_output(dest, "wb") as stream:
        _write_blocks(stream, ",".join(names), (_formatted(part, specs) for block in blocks
                                                for part in _recording_blocks(block, len(names))))


def _euler_deg(quat: np.ndarray) -> np.ndarray:
    """[roll, pitch, yaw] degrees (intrinsic Z-Y-X) equal to ``Orientation.euler_deg()``: the closed form
    (three times faster than scipy), and scipy's own answer within 0.01° of gimbal lock (pitch = ±90°),
    where roll and yaw are not unique and scipy's choice (roll 0) is the one to match."""
    quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    w, x, y, z = quat.T
    angles = np.empty((len(quat), 3))
    sin_pitch = np.clip(2 * (w * y - z * x), -1.0, 1.0)
    angles[:, 0] = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    angles[:, 1] = np.arcsin(sin_pitch)
    angles[:, 2] = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    np.degrees(angles, out=angles)
    locked = np.flatnonzero(np.abs(sin_pitch) > np.cos(np.radians(0.01)))
    if locked.size:
        from imutool import rotations
        # writer threads: catch_warnings swaps the process-wide filters, so one thread at a time
        with _WARNINGS_LOCK, warnings.catch_warnings():
            warnings.simplefilter("ignore")   # scipy's "gimbal lock detected": expected here
            angles[locked] = rotations.euler_deg(quat[locked])
    return angles


_WARNINGS_LOCK = threading.Lock()


class RecordingWriter:
    """Streaming recording CSV for live recording.

    A file path is written in place (no temp file, so a killed recorder leaves a readable CSV).
    The rows of each ``add_imu`` call are held until the next call, so that the ``add_mag`` samples
    of the same batch can be merged in time order, and are then written and flushed: a killed
    recorder loses at most its last batch (at worst a partial last line, which the reader drops
    with a :class:`TruncatedLineWarning`). ``dest='-'`` writes to stdout. Magnetometer samples given
    with ``add_imu`` share the IMU row; those from ``add_mag`` get rows of their own. The header always
    has mx,my,mz; ``meta`` is kept on the object but not written (CSV has no place for it).
    """

    def __init__(self, dest, meta: dict | None = None, temperature: bool = False):
        self.dest, self.meta = dest, dict(meta or {})
        self.temperature = temperature
        self.names = list(NAMES[:10]) + (["temperature"] if temperature else [])
        if str(dest) == "-":
            import sys
            self._stream, self._owned = sys.stdout.buffer, False
        else:
            self._stream, self._owned = InPlaceWriter(dest), True
        self._pending = None
        self._stream.write(",".join(self.names).encode() + b"\n")
        self._stream.flush()
        self.samples = self.mag_samples = 0

    def add_imu(self, time, acc, gyr, mag=None, temperature=None) -> None:
        """IMU samples (k,), (k,3), (k,3) in SI units; ``mag`` (k,3) with NaN rows where there is none."""
        time = np.atleast_1d(np.asarray(time, dtype=np.float64))
        table = np.full((len(time), len(self.names)), _EMPTY)
        table[:, 0], table[:, 1:4], table[:, 4:7] = time, acc, gyr
        if mag is not None:
            mag = np.asarray(mag, dtype=np.float64).reshape(-1, 3)
            present = ~np.isnan(mag).all(axis=1)
            table[present, 7:10] = mag[present]
            self.mag_samples += int(present.sum())
        if self.temperature and temperature is not None:
            table[:, 10] = temperature
        self.samples += len(time)
        self._emit(self._pending)
        self._pending = table

    def add_mag(self, time, mag) -> None:
        """Magnetometer samples at their own times: (k,) s and (k,3) µT."""
        time = np.atleast_1d(np.asarray(time, dtype=np.float64))
        table = np.full((len(time), len(self.names)), _EMPTY)
        table[:, 0], table[:, 7:10] = time, mag
        self.mag_samples += len(time)
        if self._pending is not None:
            table = np.concatenate([self._pending, table])
            table = table[np.argsort(table[:, 0], kind="stable")]  # equal times: the IMU row first
            self._pending = None
        self._emit(table)

    def _emit(self, table) -> None:
        if table is not None and len(table):
            self._stream.write(_csvformat.format_rows(table, table.shape[1], [SHORTEST] * table.shape[1]))
            self._stream.flush()

    def close(self) -> None:
        """Write what is held and close the file (not stdout). Safe to call twice."""
        if self._stream is None:
            return
        try:
            pending, self._pending = self._pending, None
            self._emit(pending)
        finally:
            if self._owned:
                self._stream.close()
            self._stream = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
