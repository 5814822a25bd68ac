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
    steps = np.diff(time)
    positive = steps[steps > 0]
    result = {"samples": int(len(time)),
              "start": _float(time[0]) if len(time) else None,
              "end": _float(time[-1]) if len(time) else None,
              "duration": float(time[-1] - time[0]) if len(time) > 1 else 0.0,
              "rate": None, "jitter": None, "step_min": None, "step_median": None, "step_max": None,
              "repeated_times": int((steps == 0).sum()),
              "gaps": {"count": 0, "longest": 0.0, "longest_at": None, "missing_samples": 0, "list": []}}
    if not positive.size:
        return result
    median = float(np.median(positive))
    is_gap = steps > GAP_FACTOR * median
    regular = steps[(steps > 0) & ~is_gap]
    result.update(rate=1.0 / median, step_median=median, step_min=float(positive.min()),
                  step_max=float(positive.max()), jitter=float(regular.std()) if regular.size else 0.0)
    where = np.flatnonzero(is_gap)
    if where.size:
        lengths = steps[where]
        longest = int(np.argmax(lengths))
        result["gaps"] = {
            "count": int(where.size),
            "longest": float(lengths[longest]),
            "longest_at": float(time[where[longest]]),
            "missing_samples": int(np.round(lengths / median - 1).sum()),
            "list": [[float(time[i]), float(steps[i])] for i in where[:MAX_LISTED_GAPS]],
        }
    return result


def _ranges(values: np.ndarray, names) -> dict:
    ranges = {}
    for column, name in enumerate(names):
        finite = values[:, column][~np.isnan(values[:, column])]
        ranges[name] = {"min": float(finite.min()), "max": float(finite.max()), "mean": float(finite.mean())} \
            if finite.size else None
    return ranges


def summarize(recording: Recording) -> dict:
    """A JSON-ready summary of ``recording`` (see the module docstring for units).

    Keys: ``samples``, ``duration``, ``rate``, ``jitter``, ``gaps``, … (IMU timing, see :func:`timing`),
    ``mag_samples``, ``mag_rate``, ``mag_jitter``, ``mag_gaps``, ``channels`` (those with at least one
    value), ``missing`` (NaN count per channel), ``ranges`` (per axis min/max/mean), ``meta``.
    """
    summary = timing(recording.time)
    channels, missing, ranges = [], {}, {}
    sources = {"acc": recording.acc, "gyr": recording.gyr}
    if recording.has_mag:
        sources["mag"] = recording.mag
    if recording.temperature is not None:
        sources["temperature"] = recording.temperature[:, None]
    for channel, values in sources.items():
        nan_rows = int(np.isnan(values).any(axis=1).sum())
        if nan_rows < len(values):
            channels.append(channel)
        missing[channel] = nan_rows
        ranges.update(_ranges(values, AXES.get(channel, (channel,))))
    mag = timing(recording.mag_time) if recording.has_mag else timing(np.empty(0))
    summary.update(
        mag_samples=mag["samples"], mag_rate=mag["rate"], mag_jitter=mag["jitter"], mag_gaps=mag["gaps"],
        mag_duration=mag["duration"], mag_start=mag["start"], mag_end=mag["end"], channels=channels,
        missing=missing, ranges=ranges, units=UNITS, meta=_json_safe(recording.meta))
    return summary


def summarize_file(path, options=None) -> dict:
    """The summary of the recording at ``path`` (read with :class:`~imutool.formats.ReadOptions` ``options``);
    a file with several IMUs: the reference sensor's summary plus ``reference`` and ``sensors`` {name: summary}."""
    from imutool.rig import load_rig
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
