"""Generic text lines: CSV, tab, space or ``label:value`` fields, with an optional line prefix.

Without a column map a line of numbers is laid out by its count (DESIGN §7):
10 = time + acc + gyr + mag, 9 = acc + gyr + mag, 7 = time + acc + gyr, 6 = acc + gyr.
A column map (``{"ax": "AccX", …}``) names header fields or ``label:`` labels, or gives 1-based
field positions (``{"ax": "2", …}``). Values are converted once to imutool units with the unit options.

Lines of numbers are scanned in bulk (``_linescan.c``) and accepted only when they agree with the stream
so far (line noise turns digits into other digits, separators into others, bytes into non-ASCII):

- field count: the layout's, fixed by the first line of numbers or a header;
- separators: no empty field (``1,,2``: a flipped ``-`` becomes ``,``);
- numeric form: a field that kept one form (integer, or d decimals) over the first ``FORM_LINES`` lines
  of numbers (all but one agreeing) must keep it; a field that later breaks its form in more than
  ``FORM_RELEASE`` of its lines (and more than 4) is taken as free-form (``%g`` printing) and released;
- checksum: a line ending in NMEA-style ``*hh`` must match (XOR of the bytes after an optional ``$``);
  once the stream has sent a checksummed line, a line without one is rejected ("missing checksum");
- in a CR LF stream a control byte right after a CR is the damaged LF and is dropped, so the next
  (intact) line is not lost with it.

Values themselves are never judged by their size or their jumps: real motion jumps. Timestamp order is
checked by the stream for every protocol (:mod:`imutool.devices.timecheck`).
"""

from __future__ import annotations

import re

import numpy as np

from imutool import units
from imutool.devices import _linescan
from imutool.devices.base import MAX_LINE, Block, Parser, Sample
from imutool.errors import ImutoolError

NAMES = ("time", "ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz", "temperature")
DEFAULT_LAYOUTS = {
    10: NAMES[:10],
    9: NAMES[1:10],
    7: NAMES[:7],
    6: NAMES[1:7],
}
#: Lines of numbers over which each field's numeric form is learnt, and the share of later lines that may
#: break a learnt form before the field is taken as free-form.
FORM_LINES = 32
FORM_RELEASE = 0.02
_LABEL = re.compile(r"\s*[:=]\s*")
_SPLIT = re.compile(r"[,;\t ]+")
_IDENT = re.compile(r"[A-Za-z_][\w.\[\]()/-]*$")
_ALIASES = {"t": "time", "temp": "temperature"}
#: _linescan statuses and the rejection reason of each (0 = numbers, 1 = other text: read in Python).
_NUMBERS, _TEXT = 0, 1
_REASONS = {2: "not text", 3: "empty field", 4: "wrong field count", 5: "checksum error", 6: "other line"}


class FieldForms:
    """The numeric form (a ``_linescan`` form code) of each of ``width`` fields, as a stream establishes it."""

    def __init__(self, width: int):
        self.width = width
        self._learning: list = []
        self.form = np.zeros(width, np.int8)
        self.fixed = np.zeros(width, bool)
        self.learnt = False
        self._misses = np.zeros(width, np.int64)
        self._checked = 0

    def check(self, codes: np.ndarray) -> np.ndarray:
        """Which rows of ``codes`` (k, width) keep the learnt forms (rows used for learning pass)."""
        ok = np.ones(len(codes), bool)
        start = 0
        if not self.learnt:
            start = min(len(codes), FORM_LINES - sum(map(len, self._learning)))
            self._learning.append(codes[:start])
            if sum(map(len, self._learning)) >= FORM_LINES:
                self._learn(np.concatenate(self._learning))
        if self.learnt and start < len(codes):
            bad = (codes[start:] != self.form) & self.fixed
            misses = self._misses + np.cumsum(bad, axis=0)
            seen = self._checked + np.arange(1, len(bad) + 1)[:, None]
            over = (misses > 4) & (misses > FORM_RELEASE * seen)        # released after this line
            bad[1:] &= ~np.maximum.accumulate(over, axis=0)[:-1]
            ok[start:] = ~bad.any(axis=1)
            self._misses += bad.sum(axis=0)
            self._checked += len(bad)
            self.fixed &= ~over.any(axis=0)
        return ok

    def _learn(self, seen: np.ndarray) -> None:
        for j in range(self.width):
            values, counts = np.unique(seen[:, j], return_counts=True)
            self.form[j] = values[np.argmax(counts)]
            self.fixed[j] = counts.max() >= len(seen) - 1
        self.learnt = True
        self._learning = []


class TextParser(Parser):
    """Parser of generic numeric text lines (see the module docstring)."""

    name = "csv"

    def __init__(self, columns: dict | None = None, prefix: str | None = None, time_unit: str = "s",
                 acc_unit: str = "m/s^2", gyr_unit: str = "rad/s", mag_unit: str = "uT"):
        super().__init__()
        self.columns = dict(columns or {})
        unknown = set(self.columns) - set(NAMES)
        if unknown:
            raise ImutoolError(f"--columns: unknown name(s) {', '.join(sorted(unknown))} "
                               f"(choose from {', '.join(NAMES)})")
        self.prefix = prefix
        self._prefix = (prefix or "").encode("ascii", "replace")
        self.scale = {"time": units.factor("time", time_unit), "a": units.factor("acc", acc_unit),
                      "g": units.factor("gyr", gyr_unit), "m": units.factor("mag", mag_unit)}
        self.raw_units = {"time": time_unit, "acc": acc_unit, "gyr": gyr_unit, "mag": mag_unit}
        self._positions = {name: int(v) - 1 for name, v in self.columns.items() if str(v).isdigit()}
        self._layout = None          # positional layout {name: index}, from a header or the first good line
        self._width = None           # the number of fields every line of that layout has
        self._forms = None           # FieldForms of that layout
        self._first = True           # the first line may have been cut by opening the port mid-line
        self._checksummed = False    # the stream has sent a line with a correct checksum
        self._crlf = None            # the stream ends its lines with CR LF (decided from its first lines)
        self._rest = b""

    # -- bytes -> lines ------------------------------------------------------------------------------
    def feed(self, data: bytes) -> list[Sample]:
        return self.feed_block(data).samples()

    def flush(self) -> list[Sample]:
        return self.flush_block().samples()

    def feed_block(self, data: bytes) -> Block:
        buffer = self._rest + data
        bound = buffer.count(b"\n") + buffer.count(b"\r")
        consumed, pieces = 0, []
        if bound:
            info = np.empty((bound, 5), np.int64)
            values = np.empty((bound, _linescan.MAX_FIELDS))
            forms = np.empty((bound, _linescan.MAX_FIELDS), np.int8)
            if self._crlf is None and bound >= 8:
                self._crlf = buffer.count(b"\r\n") * 2 >= 0.9 * bound
            n, consumed = _linescan.scan(buffer, self._prefix, bool(self._crlf), info, values, forms)
            pieces = self._lines(buffer, info[:n], values[:n], forms[:n])
        self._rest = buffer[consumed:]
        if len(self._rest) > MAX_LINE:
            self.rejected["overlong line"] += 1
            self._rest = b""
        return Block.concat(pieces)

    def flush_block(self) -> Block:
        if self._rest.strip():
            self.rejected["partial last line"] += 1
        self._rest = b""
        return Block.empty()

    def _lines(self, buffer: bytes, info, values, forms) -> list[Block]:
        """Runs of lines of numbers in bulk, every other line one by one, in order."""
        status = info[:, 3]
        pieces, i, n = [], 0, len(info)
        while i < n:
            if status[i] == _NUMBERS and self._layout is not None and not self._first:
                others = np.flatnonzero(status[i:] != _NUMBERS)
                j = i + int(others[0]) if len(others) else n
                pieces.append(self._numbers(info[i:j], values[i:j], forms[i:j]))
                i = j
                continue
            sample = self._line(buffer, info[i], values[i], forms[i])
            if sample is not None:
                pieces.append(Block.from_samples([sample]))
            i += 1
        return pieces

    def _line(self, buffer: bytes, info, values, forms) -> Sample | None:
        start, end, count, status, checksum = (int(v) for v in info)
        if status in _REASONS:
            self.rejected[_REASONS[status]] += 1
            if status != 2:                # (bytes that are not text leave the first line to come)
                self._first = False
            return None
        first, self._first = self._first, False
        if status == _TEXT:
            return self._text(buffer[start:end].decode("ascii"), checksum)
        if first and self.prefix is None:
            self.rejected["partial first line"] += 1
            return None
        if self._layout is None and not self._establish(count):
            return None
        block = self._numbers(info[None], values[None], forms[None])
        return block.samples()[0] if len(block) else None

    # -- lines of numbers --------------------------------------------------------------------------
    def _establish(self, count: int) -> bool:
        """Fix the positional layout from the first line of ``count`` numbers (False: no layout fits)."""
        if self._positions:
            if max(self._positions.values()) >= count:
                self.rejected["wrong field count"] += 1
                return False
            layout = dict(self._positions)
        elif count in DEFAULT_LAYOUTS:
            layout = {name: i for i, name in enumerate(DEFAULT_LAYOUTS[count])}
        else:
            self.rejected["wrong field count"] += 1
            return False
        self._set_layout(layout, count)
        return True

    def _set_layout(self, layout: dict, width: int) -> None:
        self._layout, self._width, self._forms = layout, width, FieldForms(width)

    def _numbers(self, info, values, forms) -> Block:
        """The samples of lines of bare numbers (k rows of ``_linescan`` output) that fit the stream."""
        keep = info[:, 2] == self._width
        self._count("wrong field count", ~keep)
        checksum = info[:, 4].astype(bool)
        if self._checksummed or checksum.any():
            required = np.maximum.accumulate(checksum) | self._checksummed
            missing = keep & required & ~checksum
            self._count("missing checksum", missing)
            keep &= ~missing
            self._checksummed |= bool(checksum.any())
        rows = np.flatnonzero(keep)
        form_ok = self._forms.check(forms[rows, :self._width])
        self._count("numeric form", ~form_ok)
        rows = rows[form_ok]
        self._time_resolution(forms[rows])
        return self._block(values[rows])

    def _count(self, reason: str, mask: np.ndarray) -> None:
        count = int(np.count_nonzero(mask))
        if count:
            self.rejected[reason] += count

    def _time_resolution(self, forms: np.ndarray) -> None:
        """The step of the time field: from its learnt form, or the last line's while learning."""
        index = self._layout.get("time")
        if index is None or (self._forms.learnt and not self._forms.fixed[index]) or not len(forms):
            self.time_resolution = None if index is None or self._forms.learnt else self.time_resolution
            return
        form = int(self._forms.form[index] if self._forms.learnt else forms[-1, index])
        decimals = 0 if form < 0 else form
        self.time_resolution = None if form == _linescan.FORM_EXPONENT else 10.0 ** -decimals * self.scale["time"]

    def _block(self, v: np.ndarray) -> Block:
        layout, n = self._layout, len(v)

        def columns(names, scale):
            if all(name in layout for name in names):
                return v[:, [layout[name] for name in names]] * scale
            return np.full((n, len(names)), np.nan)

        return Block(columns(["time"], self.scale["time"])[:, 0], columns(["ax", "ay", "az"], self.scale["a"]),
                     columns(["gx", "gy", "gz"], self.scale["g"]), columns(["mx", "my", "mz"], self.scale["m"]),
                     columns(["temperature"], 1.0)[:, 0])

    # -- other text ----------------------------------------------------------------------------------
    def _text(self, text: str, checksum: int) -> Sample | None:
        """A header, banner, ``label:value`` line or a line of numbers Python reads but imutool does not."""
        text = _LABEL.sub(":", text.strip())
        tokens = [t for t in _SPLIT.split(text) if t]
        if tokens and all(":" in t for t in tokens):
            if self._checksummed and not checksum:
                self.rejected["missing checksum"] += 1
                return None
            self._checksummed |= bool(checksum)
            return self._labelled(tokens)
        try:
            [float(t) for t in tokens]
        except ValueError:
            self._header_or_banner(tokens)
            return None
        self.rejected["bad number"] += 1      # nan, inf, 1_000: not a measurement
        return None

    def _labelled(self, tokens: list[str]) -> Sample | None:
        fields = {}
        for token in tokens:
            label, _, value = token.partition(":")
            try:
                fields[label] = float(value)
            except ValueError:
                self.rejected["bad number"] += 1
                return None
        return self._sample(self._match(fields))

    def _header_or_banner(self, tokens: list[str]) -> None:
        """A line of names is a header (it defines the layout); any other text is a banner."""
        if len(tokens) >= 6 and all(_IDENT.match(t) for t in tokens):
            layout = {**self._match({t: i for i, t in enumerate(tokens)}), **self._positions}
            if all(n in layout for n in NAMES[1:7]):
                self._set_layout(layout, len(tokens))
                self._first = False
                self.rejected["header line"] += 1
                return
        self.rejected["banner or text"] += 1

    def _match(self, available: dict) -> dict:
        """imutool name -> value of ``available`` (label -> value): by the ``columns`` map where it names a
        label, else by the imutool name itself in any case (or its alias: t, temp)."""
        lowered = {label.lower(): value for label, value in available.items()}
        found = {}
        for name in NAMES:
            label = self.columns.get(name)
            if label is not None:
                if label in available:
                    found[name] = available[label]
                continue
            for key in (name, *(alias for alias, of in _ALIASES.items() if of == name)):
                if key in lowered:
                    found[name] = lowered[key]
                    break
        return found

    def _sample(self, named: dict) -> Sample | None:
        try:
            a = self.scale["a"]
            acc = (named["ax"] * a, named["ay"] * a, named["az"] * a)
            g = self.scale["g"]
            gyr = (named["gx"] * g, named["gy"] * g, named["gz"] * g)
        except KeyError:
            self.rejected["missing fields"] += 1
            return None
        mag = None
        if all(k in named for k in ("mx", "my", "mz")):
            m = self.scale["m"]
            mag = (named["mx"] * m, named["my"] * m, named["mz"] * m)
        time = named.get("time")
        if time is not None:
            time *= self.scale["time"]
        return Sample(time, acc, gyr, mag, named.get("temperature"))
