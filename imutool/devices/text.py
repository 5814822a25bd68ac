"""Generic text lines: CSV, tab, space or ``label:value`` fields, with an optional line prefix.

Without a column map a line of numbers is laid out by its count (DESIGN §7):
10 = time + acc + gyr + mag, 9 = acc + gyr + mag, 7 = time + acc + gyr, 6 = acc + gyr.
A column map (``{"ax": "AccX", …}``) names header fields or ``label:`` labels, or gives 1-based
field positions (``{"ax": "2", …}``). Values are converted once to imutool units with the unit options.
"""

from __future__ import annotations

import re

from imutool import units
from imutool.devices.base import LineParser, Sample
from imutool.errors import ImutoolError

NAMES = ("time", "ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz", "temperature")
DEFAULT_LAYOUTS = {
    10: NAMES[:10],
    9: NAMES[1:10],
    7: NAMES[:7],
    6: NAMES[1:7],
}
_SPLIT = re.compile(r"[,;\t ]+")
_LABEL = re.compile(r"\s*[:=]\s*")
_IDENT = re.compile(r"[A-Za-z_][\w.\[\]()/-]*$")
_ALIASES = {"t": "time", "temp": "temperature"}


class TextParser(LineParser):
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
        self.scale = {"time": units.factor("time", time_unit), "a": units.factor("acc", acc_unit),
                      "g": units.factor("gyr", gyr_unit), "m": units.factor("mag", mag_unit)}
        self.raw_units = {"time": time_unit, "acc": acc_unit, "gyr": gyr_unit, "mag": mag_unit}
        self._positions = {name: int(v) - 1 for name, v in self.columns.items() if str(v).isdigit()}
        self._layout = None          # positional layout {name: index}, from a header or the first good line
        self._width = None           # the number of fields every line of that layout has
        self._first = True           # the first line may have been cut by opening the port mid-line

    def line(self, text: str) -> Sample | None:
        first, self._first = self._first, False
        if self.prefix is not None:
            if not text.startswith(self.prefix):
                self.rejected["other line"] += 1
                return None
            text = text[len(self.prefix):]
        text = _LABEL.sub(":", text.strip())
        tokens = [t for t in _SPLIT.split(text) if t]
        if tokens and all(":" in t for t in tokens):
            return self._labelled(tokens)
        try:
            values = [float(t) for t in tokens]
        except ValueError:
            self._header_or_banner(tokens)
            return None
        if first and self.prefix is None:
            self.rejected["partial first line"] += 1
            return None
        return self._positional(values)

    def _positional(self, values: list[float]) -> Sample | None:
        if self._layout is None:
            if self._positions:
                if max(self._positions.values()) >= len(values):
                    self.rejected["wrong field count"] += 1
                    return None
                self._layout = dict(self._positions)
            elif len(values) in DEFAULT_LAYOUTS:
                self._layout = {name: i for i, name in enumerate(DEFAULT_LAYOUTS[len(values)])}
            else:
                self.rejected["wrong field count"] += 1
                return None
            self._width = len(values)
        if len(values) != self._width:
            self.rejected["wrong field count"] += 1
            return None
        return self._sample({name: values[i] for name, i in self._layout.items()})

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
                self._layout, self._width = layout, len(tokens)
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
