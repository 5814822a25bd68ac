"""What a recording holds: sample counts, rates, timing jitter, gaps, channels and value ranges.

``summarize(recording)`` returns plain Python numbers (JSON-ready) in imutool's units: seconds, Hz,
m/s², rad/s, µT, °C. ``format_summary`` renders the same dictionary as aligned text for people.
"""

from __future__ import annotations

import json
import math

import numpy as np

from imutool.recording import Recording

#: A time step longer than this many median steps is a gap (at least one sample missing).
GAP_FACTOR = 1.5
MAX_LISTED_GAPS = 10
AXES = {"acc": ("ax", "ay", "az"), "gyr": ("gx", "gy", "gz"), "mag": ("mx", "my", "mz")}
UNITS = {"acc": "m/s^2", "gyr": "rad/s", "mag": "uT", "temperature": "degC"}


def _float(value) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def timing(time: np.ndarray) -> dict:
    """Rate and timing of a timestamp series: median rate (Hz), jitter (std of the steps outside gaps, s),
    step range (s), repeated timestamps, and gaps (steps > GAP_FACTOR × median step)."""
    series = Timing()
    series.add(time)
    gaps = series.gap_list()
    if gaps is not None:
        gaps.add(time)
    return series.result(gaps)


class Timing:
    """:func:`timing` of a timestamp series given a block at a time (:meth:`add`); the gaps are listed
    by a second look at the series (:meth:`gap_list`), once the median step is known. Exact whatever the
    blocks: the distinct steps are counted (exact.StepCounts), the jitter is their exact standard deviation."""

    def __init__(self):
        from imutool.exact import StepCounts

        self.n, self.start, self.end, self.steps, self.repeated = 0, None, None, StepCounts(), 0
        self.longest, self.longest_at = 0.0, None

    def add(self, time: np.ndarray) -> None:
        if not len(time):
            return
        steps = np.diff(time) if self.end is None else np.diff(time, prepend=self.end)
        self.steps.add(steps[steps > 0])
        self.repeated += int((steps == 0).sum())
        if len(steps):
            i = int(np.argmax(steps))
            if steps[i] > self.longest:          # the first of the longest: where it starts
                self.longest = float(steps[i])
                self.longest_at = float(time[i] if self.end is None else (self.end if i == 0 else time[i - 1]))
        self.start = time[0] if self.start is None else self.start
        self.end, self.n = time[-1], self.n + len(time)

    def threshold(self) -> float:
        return GAP_FACTOR * self.steps.median()

    def gap_count(self) -> int:
        return int(self.counts_above().sum()) if self.steps.total else 0

    def counts_above(self) -> np.ndarray:
        return self.steps.counts[self.steps.values > self.threshold()]

    def gap_list(self) -> "GapList | None":
        """The collector of the first gaps (MAX_LISTED_GAPS) for the second look; None when there are none."""
        return GapList(self.threshold()) if self.gap_count() else None

    def result(self, gaps: "GapList | None") -> dict:
        result = {"samples": self.n, "start": _float(self.start) if self.n else None,
                  "end": _float(self.end) if self.n else None,
                  "duration": float(self.end - self.start) if self.n > 1 else 0.0,
                  "rate": None, "jitter": None, "step_min": None, "step_median": None, "step_max": None,
                  "repeated_times": self.repeated,
                  "gaps": {"count": 0, "longest": 0.0, "longest_at": None, "missing_samples": 0, "list": []}}
        values = self.steps.values
        if not len(values):
            return result
        median = self.steps.median()
        regular = values <= GAP_FACTOR * median
        result.update(rate=1.0 / median, step_median=median, step_min=float(values[0]),
                      step_max=float(values[-1]), jitter=self.steps.std(regular))
        if gaps is not None:
            missing = np.round(values[~regular] / median - 1).astype(np.int64)
            result["gaps"] = {"count": self.gap_count(), "longest": self.longest, "longest_at": self.longest_at,
                              "missing_samples": int((missing * self.steps.counts[~regular]).sum()),
                              "list": gaps.found}
        return result


class GapList:
    """The first MAX_LISTED_GAPS steps longer than ``threshold`` (s) of a series given a block at a time:
    [time at the gap's start, step]."""

    def __init__(self, threshold: float):
        self.threshold, self.found, self.last = threshold, [], None

    def add(self, time: np.ndarray) -> None:
        if not len(time) or len(self.found) >= MAX_LISTED_GAPS:
            self.last = time[-1] if len(time) else self.last
            return
        starts = time if self.last is None else np.concatenate([[self.last], time])
        steps = np.diff(starts)
        for i in np.flatnonzero(steps > self.threshold)[:MAX_LISTED_GAPS - len(self.found)].tolist():
            self.found.append([float(starts[i]), float(steps[i])])
        self.last = time[-1]


class _Values:
    """Per axis: count of values, NaN rows, min, max and the exact sum, given a block at a time."""

    def __init__(self, names):
        from imutool.exact import ExactSum

        self.names, self.rows, self.nan_rows = names, 0, 0
        self.low, self.high = [np.inf] * len(names), [-np.inf] * len(names)
        self.sums = [ExactSum() for _ in names]

    def add(self, values: np.ndarray) -> None:
        self.rows += len(values)
        self.nan_rows += int(np.isnan(values).any(axis=1).sum())
        for column in range(len(self.names)):
            finite = values[:, column][~np.isnan(values[:, column])]
            if finite.size:
                self.low[column] = min(self.low[column], float(finite.min()))
                self.high[column] = max(self.high[column], float(finite.max()))
                self.sums[column].add(finite)

    def ranges(self) -> dict:
        return {name: {"min": low, "max": high, "mean": total.mean()} if total.count else None
                for name, low, high, total in zip(self.names, self.low, self.high, self.sums)}


class _Summary:
    """The summary of a recording given as Recording blocks (:meth:`add`), then its gaps (:meth:`list_gaps`)."""

    def __init__(self, temperature: bool):
        self.imu, self.mag = Timing(), Timing()
        self.values = {"acc": _Values(AXES["acc"]), "gyr": _Values(AXES["gyr"]), "mag": _Values(AXES["mag"])}
        if temperature:
            self.values["temperature"] = _Values(("temperature",))
        self.gaps = None

    def add(self, recording: Recording) -> None:
        self.imu.add(recording.time)
        for name in ("acc", "gyr"):
            self.values[name].add(getattr(recording, name))
        if recording.has_mag:
            self.mag.add(recording.mag_time)
            self.values["mag"].add(recording.mag)
        if "temperature" in self.values and recording.temperature is not None:
            self.values["temperature"].add(recording.temperature[:, None])

    def gap_lists(self):
        """The (IMU, magnetometer) GapLists to fill by a second look at the times (None: no gap)."""
        self.gaps = (self.imu.gap_list(), self.mag.gap_list())
        return self.gaps

    def result(self, meta: dict) -> dict:
        imu_gaps, mag_gaps = self.gaps or (None, None)
        summary = self.imu.result(imu_gaps)
        channels, missing, ranges = [], {}, {}
        for channel, values in self.values.items():
            if channel == "mag" and not values.rows:
                continue
            if values.nan_rows < values.rows:
                channels.append(channel)
            missing[channel] = values.nan_rows
            ranges.update(values.ranges())
        mag = self.mag.result(mag_gaps)
        summary.update(
            mag_samples=mag["samples"], mag_rate=mag["rate"], mag_jitter=mag["jitter"], mag_gaps=mag["gaps"],
            mag_duration=mag["duration"], mag_start=mag["start"], mag_end=mag["end"], channels=channels,
            missing=missing, ranges=ranges, units=UNITS, meta=_json_safe(meta))
        return summary


def summarize(recording: Recording) -> dict:
    """A JSON-ready summary of ``recording`` (see the module docstring for units).

    Keys: ``samples``, ``duration``, ``rate``, ``jitter``, ``gaps``, … (IMU timing, see :func:`timing`),
    ``mag_samples``, ``mag_rate``, ``mag_jitter``, ``mag_gaps``, ``channels`` (those with at least one
    value), ``missing`` (NaN count per channel), ``ranges`` (per axis min/max/mean), ``meta``.
    Means and the jitter are exact (correctly rounded), so the summary of a recording streamed block by
    block (:func:`summarize_file`) is the same to the last bit.
    """
    summary = _Summary(recording.temperature is not None)
    summary.add(recording)
    imu_gaps, mag_gaps = summary.gap_lists()
    if imu_gaps is not None:
        imu_gaps.add(recording.time)
    if mag_gaps is not None and recording.has_mag:
        mag_gaps.add(recording.mag_time)
    return summary.result(recording.meta)


def summarize_stream(stream) -> dict:
    """:func:`summarize` of a formats.stream.Stream, read block by block: once, and a second time (only
    the times are looked at) when there are gaps to list."""
    summary = _Summary(stream.temperature)
    for block in stream.blocks(paired=False):
        summary.add(block)
    imu_gaps, mag_gaps = summary.gap_lists()
    if imu_gaps is not None or mag_gaps is not None:
        for block in stream.blocks(paired=False):
            if imu_gaps is not None:
                imu_gaps.add(block.time)
            if mag_gaps is not None and block.has_mag:
                mag_gaps.add(block.mag_time)
    return summary.result(stream.meta)


def summarize_file(path, options=None) -> dict:
    """The summary of the recording at ``path`` (read with :class:`~imutool.formats.ReadOptions` ``options``);
    a file with several IMUs: the reference sensor's summary plus ``reference`` and ``sensors`` {name: summary}.
    imutool's own MCAP and CSV files of one IMU are read block by block (formats.stream: constant memory)."""
    from imutool.formats.stream import Fallback, open_stream, streamed
    from imutool.rig import load_rig

    found = {}

    def work():
        found["summary"] = summarize_stream(open_stream(path, options))
    try:
        if streamed(work):
            return found["summary"]
    except Fallback:
        pass
    rig = load_rig(path, options)
    summaries = {name: summarize(recording) for name, recording in rig.sensors.items()}
    first = summaries[rig.reference]
    return first if len(rig) == 1 else dict(first, reference=rig.reference, sensors=summaries)


def format_file_summary(summary: dict, name: str) -> str:
    """:func:`format_summary` of a :func:`summarize_file` result: one block, or one per sensor of a rig."""
    sensors = summary.get("sensors")
    if not sensors:
        return format_summary(summary, name)
    head = f"{name}: {len(sensors)} IMUs: {', '.join(sensors)} (reference {summary['reference']})\n\n"
    return head + "\n".join(format_summary(one, f"{name} [{sensor}]") for sensor, one in sensors.items())


def _json_safe(meta: dict) -> dict:
    safe = {}
    for key, value in (meta or {}).items():
        try:
            json.dumps(value)
        except (TypeError, ValueError):
            value = str(value)
        safe[str(key)] = value
    return safe


def _number(value, fmt: str = ".6g", unit: str = "") -> str:
    return "n/a" if value is None else f"{value:{fmt}}{unit}"


def format_summary(summary: dict, name: str = "") -> str:
    """The summary as aligned plain text (one ``label  value`` line each, then a table of ranges)."""
    rows = []
    if name:
        rows.append(("file", name))
    meta = summary.get("meta", {})
    topics = meta.get("topics") if meta.get("format") != "mcap" else \
        {"imu": meta.get("mcap", {}).get("imu_topic"), "mag": meta.get("mcap", {}).get("mag_topic")}
    if topics and (topics.get("imu") or topics.get("mag")):    # what was read from a bag or log
        read = ", ".join(f"{what} {topics[what]}" for what in ("imu", "mag") if topics.get(what))
        rows.append(("format", f"{meta.get('format', '?')}: {read}"))
    csv = summary.get("meta", {}).get("csv", {})
    if csv.get("dialect"):
        rows.append(("dialect", csv["dialect"]))
    if csv.get("preamble_lines"):
        shown = " | ".join(line[:40] for line in csv["preamble"][:3])
        rows.append(("preamble", f"{csv['preamble_lines']} line(s) skipped ({shown})"))
    if csv.get("time"):
        rows.append(("time", csv["time"]))
    counted = csv.get("time", "").startswith("sample numbers")   # no time: "seconds" are sample numbers
    rows.append(("samples", f"{summary['samples']} IMU, {summary['mag_samples']} magnetometer"))
    if summary["samples"]:
        rows.append(("duration", _span(summary["duration"], summary["start"], summary["end"], counted)))
        rows.append(("rate", _rate_text(summary["rate"], summary["jitter"], summary, counted)))
        rows.append(("gaps", _gap_text(summary["gaps"])))
    if summary["repeated_times"]:
        rows.append(("repeated", f"{summary['repeated_times']} repeated timestamps"))
    if summary["mag_samples"]:
        if not summary["samples"]:
            rows.append(("mag duration", _span(summary["mag_duration"], summary["mag_start"], summary["mag_end"],
                                               counted)))
        rows.append(("mag rate", _rate_text(summary["mag_rate"], summary["mag_jitter"], counted=counted)))
        rows.append(("mag gaps", _gap_text(summary["mag_gaps"])))
    rows.append(("channels", ", ".join(summary["channels"]) or "none"))
    gaps_in = [f"{k} {v}" for k, v in summary["missing"].items() if v and k in summary["channels"]]
    if gaps_in:
        rows.append(("missing", ", ".join(gaps_in) + " samples with NaN"))
    if "skipped_rows" in summary.get("meta", {}):
        rows.append(("skipped", f"{summary['meta']['skipped_rows']} bad rows"))
    width = max(len(label) for label, _ in rows)
    lines = [f"{label:<{width}}  {value}" for label, value in rows]
    lines.append("")
    lines.append(f"{'axis':<11}  {'min':>12}  {'max':>12}  {'mean':>12}  unit")
    for axis, stats in summary["ranges"].items():
        channel = next((c for c, names in AXES.items() if axis in names), axis)
        if channel not in summary["channels"]:
            continue
        if stats is None:
            lines.append(f"{axis:<11}  {'(no values)':>12}")
            continue
        lines.append(f"{axis:<11}  {stats['min']:>12.6g}  {stats['max']:>12.6g}  {stats['mean']:>12.6g}  "
                     f"{UNITS[channel]}")
    return "\n".join(lines)


def _span(duration, start, end, counted=False) -> str:
    if counted:
        return "n/a (no time column; give --rate HZ)"
    span = f" ({start:.6g} s to {end:.6g} s)" if start is not None else ""
    return f"{duration:.3f} s{span}"


def _rate_text(rate, jitter, summary=None, counted=False) -> str:
    if counted:
        return "n/a"
    if rate is None:
        return "n/a (fewer than two distinct timestamps)"
    text = f"{rate:.6g} Hz median, jitter {_seconds(jitter)}"
    if summary is not None:
        text += f" (steps {_seconds(summary['step_min'])} to {_seconds(summary['step_max'])})"
    return text


def _seconds(value: float) -> str:
    """A short duration: 3 significant digits in s, ms or µs; below 1 ns it is 0."""
    if value < 1e-9:
        return "0 s"
    for scale, unit in ((1.0, "s"), (1e-3, "ms"), (1e-6, "µs")):
        if value >= scale:
            return f"{value / scale:.3g} {unit}"
    return f"{value / 1e-9:.3g} ns"


def _gap_text(gaps: dict) -> str:
    if not gaps["count"]:
        return "none"
    return (f"{gaps['count']} (longest {gaps['longest']:.4g} s at {gaps['longest_at']:.6g} s, "
            f"about {gaps['missing_samples']} samples missing)")
