"""ROS 2 bags (rosbag2, MCAP or sqlite3 storage) to log CSVs, through the ``rosbags`` library.

A small YAML mapping says which topic and field give each log column and in which unit:

    stamp: header          # header: the message's header.stamp (default); log: the bag's
                           # receive time
    rate_hz: 1000          # the uniform grid (default: from the median stamp step)
    max_gap_s: 0.01        # a longer gap between stamps splits the run (default 5 steps)
    columns:               # log column -> where it comes from
      theta2: {topic: /joint_states, field: position, joint: joint2, unit: rad}
      theta5: {topic: /joint_states, field: position, joint: joint5, unit: deg}
      tau2:   {topic: /motor_current, field: data, index: 0, unit: A}
      tau5:   {topic: /motor_current, field: data, index: 1, unit: A}
    delay:                 # optional: command-to-response delay, estimated and reported
      command:  {topic: /effort_controller/commands, field: data, index: 0, unit: N m}
      response: {topic: /joint_states, field: effort, joint: joint2, unit: N m}

Columns: those of the log contract (``io/log_csv``): t is made here; theta2, theta5, tau2,
tau5 are required. field: an attribute path of the message ("position", "data",
"twist.linear.x"); joint: picks the array entry whose ``name`` matches (JointState), index: by
position. Units (``UNITS``): angles rad, deg, counts (the params' encoder counts per joint
revolution); rates rad/s, deg/s, counts/s; torque N m; current A or mA, turned into joint
torque with the params' torque constant x gear ratio x efficiency. Optional per column:
``scale`` (multiplies the raw value) and ``offset`` (added after conversion, SI).

Every column is resampled (linear interpolation, ``numpy.interp``) from its own stamps onto
one uniform grid, so stamp jitter and topics published at different instants end up on the
control ticks; a gap longer than ``max_gap_s`` on any mapped topic splits the run into
segments, each its own log. Problems are ``BagError`` with one line.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import re
from pathlib import Path

import numpy as np

from fivebar_jax.io.files import is_number, json_number, read_input_bytes

from fivebar_jax.io.log_csv import ALL_COLUMNS, write_log

REQUIRED = ("theta2", "theta5", "tau2", "tau5")
ANGLE_UNITS = {"rad": 1.0, "deg": np.pi / 180.0}
RATE_UNITS = {"rad/s": 1.0, "deg/s": np.pi / 180.0}
TORQUE_UNITS = {"N m": 1.0, "Nm": 1.0, "N*m": 1.0}
CURRENT_UNITS = {"A": 1.0, "mA": 1e-3}
UNITS = {"angle": (*ANGLE_UNITS, "counts"), "rate": (*RATE_UNITS, "counts/s"),
         "torque": (*TORQUE_UNITS, *CURRENT_UNITS), "current": tuple(CURRENT_UNITS)}
STAMPS = ("header", "log")
DEFAULT_GAP_STEPS = 5.0
MIN_SEGMENT_S = 0.2  # shorter segments (between gaps) are dropped, with a note


class BagError(ValueError):
    """A bag or mapping that cannot be converted; one line naming the file and the problem."""


def _kind(column: str) -> str:
    if column.startswith("theta"):
        return "angle"
    if column.startswith("omega"):
        return "rate"
    if column.startswith("tau"):
        return "torque"
    if column in ("i2", "i5"):
        return "current"
    return "other"


@dataclasses.dataclass(frozen=True)
class Source:
    """Where one signal comes from: topic, field path, joint name or index, unit, scale,
    offset."""

    topic: str
    field: str
    joint: str | None = None
    index: int | None = None
    unit: str | None = None
    scale: float = 1.0
    offset: float = 0.0


@dataclasses.dataclass(frozen=True)
class Mapping:
    """A parsed mapping: columns (log column -> Source), stamp, rate_hz, max_gap_s, delay
    ((command Source, response Source) or None), path."""

    columns: dict
    stamp: str = "header"
    rate_hz: float | None = None
    max_gap_s: float | None = None
    delay: tuple | None = None
    path: str = "<mapping>"

    def to_dict(self) -> dict:
        return {"stamp": self.stamp, "rate_hz": self.rate_hz, "max_gap_s": self.max_gap_s,
                "columns": {k: dataclasses.asdict(v) for k, v in self.columns.items()},
                "delay": None if self.delay is None else
                {"command": dataclasses.asdict(self.delay[0]),
                 "response": dataclasses.asdict(self.delay[1])}}


def _source(where, d, kind) -> Source:
    if not isinstance(d, dict):
        raise BagError(f"{where}: must be a mapping with topic and field")
    unknown = sorted(set(d) - {f.name for f in dataclasses.fields(Source)})
    if unknown:
        raise BagError(f"{where}: unknown key(s) {unknown}")
    for key in ("topic", "field"):
        if not isinstance(d.get(key), str) or not d[key]:
            raise BagError(f"{where}: needs {key} (a string)")
    if d.get("joint") is not None and d.get("index") is not None:
        raise BagError(f"{where}: give joint or index, not both")
    if d.get("index") is not None and not (isinstance(d["index"], int)
                                           and not isinstance(d["index"], bool)
                                           and d["index"] >= 0):
        raise BagError(f"{where}: index must be an integer >= 0")
    if d.get("joint") is not None and not isinstance(d["joint"], str):
        raise BagError(f"{where}: joint must be a string (the joint's name)")
    unit = d.get("unit")
    default = {"angle": "rad", "rate": "rad/s", "torque": "N m", "current": "A"}.get(kind)
    unit = default if unit is None else str(unit)
    if kind in UNITS and unit not in UNITS[kind]:
        raise BagError(f"{where}: unit {unit!r} is not one of {list(UNITS[kind])}")
    scale = json_number(f"{where}.scale", d.get("scale", 1.0), BagError)
    offset = json_number(f"{where}.offset", d.get("offset", 0.0), BagError)
    return Source(topic=d["topic"], field=d["field"], joint=d.get("joint"),
                  index=d.get("index"), unit=unit, scale=scale, offset=offset)


def _yaml_loader():
    """PyYAML's safe loader that also reads ``1e-3`` (an exponent without a dot) as a
    number, as YAML 1.2 does; YAML 1.1 makes it a string. Quoted values stay strings."""
    import yaml

    class Loader(yaml.SafeLoader):
        pass

    Loader.add_implicit_resolver(
        "tag:yaml.org,2002:float",
        re.compile(r"^[-+]?[0-9][0-9_]*(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"), list("-+0123456789"))
    return Loader


def read_mapping(path) -> Mapping:
    """Parse a mapping YAML (see the module docstring); BagError with the reason."""
    import yaml

    path = str(path)
    try:
        d = yaml.load(read_input_bytes(path, BagError), Loader=_yaml_loader())
    except yaml.YAMLError as exc:
        raise BagError(f"{path}: malformed YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(d, dict) or not isinstance(d.get("columns"), dict):
        raise BagError(f"{path}: needs a 'columns' mapping (log column -> topic, field, unit)")
    unknown = sorted(set(d) - {"columns", "stamp", "rate_hz", "max_gap_s", "delay"})
    if unknown:
        raise BagError(f"{path}: unknown key(s) {unknown}")
    cols = {}
    for name, spec in d["columns"].items():
        if name not in ALL_COLUMNS or name == "t":
            raise BagError(f"{path}: columns.{name}: not a log column "
                           f"(one of {[c for c in ALL_COLUMNS if c != 't']})")
        cols[name] = _source(f"{path}: columns.{name}", spec, _kind(name))
    missing = [c for c in REQUIRED if c not in cols
               and not (c.startswith("tau") and "i" + c[3:] in cols)]
    if missing:
        raise BagError(f"{path}: columns {missing} missing (need {list(REQUIRED)})")
    stamp = d.get("stamp", "header")
    if stamp not in STAMPS:
        raise BagError(f"{path}: stamp must be one of {list(STAMPS)}, got {stamp!r}")
    for key in ("rate_hz", "max_gap_s"):
        v = d.get(key)
        if v is not None and not (is_number(v) and v > 0):
            raise BagError(f"{path}: {key} must be a number > 0, got {v!r}")
    delay = d.get("delay")
    if delay is not None:
        if not isinstance(delay, dict) or set(delay) != {"command", "response"}:
            raise BagError(f"{path}: delay needs exactly command and response")
        delay = (_source(f"{path}: delay.command", delay["command"], "torque"),
                 _source(f"{path}: delay.response", delay["response"], "torque"))
    return Mapping(columns=cols, stamp=stamp, rate_hz=d.get("rate_hz"),
                   max_gap_s=d.get("max_gap_s"), delay=delay, path=path)


def is_bag(path) -> bool:
    """A rosbag2 folder (with metadata.yaml), or a .mcap / .db3 file inside one."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").exists()
    return p.suffix in (".mcap", ".db3") and (p.parent / "metadata.yaml").exists()


def _bag_dir(path) -> Path:
    p = Path(path)
    return p if p.is_dir() else p.parent


def bag_sha256(path) -> str:
    """SHA-256 over the bag folder's files (names and bytes, sorted by name)."""
    h = hashlib.sha256()
    for f in sorted(_bag_dir(path).iterdir()):
        if f.is_file():
            h.update(f.name.encode() + b"\0")
            h.update(f.read_bytes())
    return h.hexdigest()


def _attr(msg, field: str, where: str):
    obj = msg
    for part in field.split("."):
        if not hasattr(obj, part):
            raise BagError(f"{where}: message has no field {field!r}")
        obj = getattr(obj, part)
    return obj


def _value(msg, src: Source, where: str) -> float:
    v = _attr(msg, src.field, where)
    if src.joint is not None:
        names = list(getattr(msg, "name", []) or [])
        if src.joint not in names:
            raise BagError(f"{where}: joint {src.joint!r} not in the message's names {names}")
        v = v[names.index(src.joint)]
    elif src.index is not None:
        if src.index >= len(v):
            raise BagError(f"{where}: index {src.index} beyond the {len(v)} values of "
                           f"{src.field!r}")
        v = v[src.index]
    elif hasattr(v, "__len__"):
        raise BagError(f"{where}: {src.field!r} is an array; give joint or index")
    return float(v)


def _stamp(msg, log_ns: int, stamp: str, where: str) -> int:
    if stamp == "log":
        return int(log_ns)
    header = getattr(msg, "header", None)
    if header is None:
        raise BagError(f"{where}: the message has no header; use 'stamp: log' in the mapping")
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def read_signals(bag, mapping: Mapping) -> dict:
    """Every mapped signal of the bag in raw units: name -> (stamps (N,) [ns, sorted, unique],
    values (N,)). Names: the log columns, plus "delay.command" / "delay.response"."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    sources = dict(mapping.columns)
    if mapping.delay is not None:
        sources["delay.command"], sources["delay.response"] = mapping.delay
    bag = str(bag)
    try:
        reader = AnyReader([_bag_dir(bag)],
                           default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:  # rosbags raises its own errors for unreadable bags
        raise BagError(f"{bag}: not a readable rosbag2 bag ({exc})") from None
    try:
        topics = {c.topic for c in reader.connections}
        for name, src in sources.items():
            if src.topic not in topics:
                raise BagError(f"{bag}: topic {src.topic!r} (for {name}) is not in the bag "
                               f"(topics: {sorted(topics)})")
        wanted = [c for c in reader.connections if c.topic in {s.topic for s in
                                                               sources.values()}]
        raw = {name: ([], []) for name in sources}
        by_topic = {}
        for name, src in sources.items():
            by_topic.setdefault(src.topic, []).append((name, src))
        for conn, log_ns, data in reader.messages(connections=wanted):
            msg = reader.deserialize(data, conn.msgtype)
            where = f"{bag}: {conn.topic}"
            ns = _stamp(msg, log_ns, mapping.stamp, where)
            for name, src in by_topic[conn.topic]:
                raw[name][0].append(ns)
                raw[name][1].append(_value(msg, src, where))
    finally:
        reader.close()
    out = {}
    for name, (stamps, values) in raw.items():
        stamps, values = np.asarray(stamps, dtype=np.int64), np.asarray(values, dtype=float)
        if len(stamps) < 2:
            raise BagError(f"{bag}: topic {sources[name].topic!r} (for {name}) has "
                           f"{len(stamps)} message(s)")
        order = np.argsort(stamps, kind="stable")
        stamps, values = stamps[order], values[order]
        keep = np.concatenate([[True], np.diff(stamps) > 0])  # a repeated stamp: first kept
        out[name] = (stamps[keep], values[keep])
    return out


def to_si(name: str, src: Source, values, params):
    """Raw values of column ``name`` -> SI (rad, rad/s, N m) by the source's unit."""
    a = params.actuators
    j = 0 if name.endswith("2") else 1
    x = np.asarray(values, dtype=float) * src.scale
    kind = _kind(name) if not name.startswith("delay.") else "torque"
    if kind == "angle":
        x = x * (2 * np.pi / float(a.encoder_counts[j]) if src.unit == "counts"
                 else ANGLE_UNITS[src.unit])
    elif kind == "rate":
        x = x * (2 * np.pi / float(a.encoder_counts[j]) if src.unit == "counts/s"
                 else RATE_UNITS[src.unit])
    elif kind == "torque":
        if src.unit in CURRENT_UNITS:
            x = x * CURRENT_UNITS[src.unit] * float(a.torque_constant[j]
                                                    * a.gear_ratio[j] * a.efficiency[j])
        else:
            x = x * TORQUE_UNITS[src.unit]
    elif kind == "current":
        x = x * CURRENT_UNITS[src.unit]
    return x + src.offset


def estimate_delay(command, response, rate_hz: float, max_lag_s: float = 0.1) -> dict:
    """Delay of ``response`` behind ``command`` (both (T,) on one grid) [s], by the peak of
    their cross-correlation (``scipy.signal.correlate``) within +-max_lag_s, refined to a
    fraction of a tick by the parabola through the peak and its neighbours. The correlation
    at each lag is the mean over the overlapping samples (unbiased), so the shrinking overlap
    does not pull the peak toward zero lag."""
    import scipy.signal

    c = scipy.signal.detrend(np.asarray(command, dtype=float))
    r = scipy.signal.detrend(np.asarray(response, dtype=float))
    xc = scipy.signal.correlate(r, c, mode="full", method="fft")
    lags = scipy.signal.correlation_lags(len(r), len(c), mode="full")
    xc = xc / (len(c) - np.abs(lags))  # per overlapping sample: no pull toward lag 0
    window = np.abs(lags) <= max_lag_s * rate_hz
    xc, lags = xc[window], lags[window]
    k = int(np.argmax(xc))
    frac = 0.0
    if 0 < k < len(xc) - 1:
        y0, y1, y2 = xc[k - 1], xc[k], xc[k + 1]
        den = y0 - 2 * y1 + y2
        frac = 0.5 * (y0 - y2) / den if den != 0 else 0.0
    norm = np.sqrt(np.mean(c**2) * np.mean(r**2))
    return {"delay_s": float((lags[k] + frac) / rate_hz),
            "correlation": float(xc[k] / norm) if norm > 0 else 0.0}


def publish_rate(stamps_ns, max_gap_s: float) -> float:
    """Rate [Hz] of jittered stamps (ns): the mean step over the gap-free stretches (the first
    to the last stamp of each, so zero-mean jitter averages out), rounded to a whole Hz when
    within 0.1 % of one."""
    d = np.diff(np.asarray(stamps_ns, dtype=np.int64)) * 1e-9
    ok = d <= max_gap_s
    mean = float(np.sum(d[ok]) / max(int(ok.sum()), 1))
    rate = 1.0 / mean
    return float(round(rate)) if abs(rate - round(rate)) <= 1e-3 * rate else rate


@dataclasses.dataclass(frozen=True)
class Segment:
    """One gap-free stretch on the uniform grid: t (T,) [s from the segment's start],
    columns (name -> (T,) SI), start_s (its first stamp, bag time [s])."""

    t: np.ndarray
    columns: dict
    start_s: float


def convert(bag, mapping: Mapping, params) -> tuple[list, dict]:
    """The bag's mapped signals on a uniform grid, split at gaps: (segments, report). The
    report has the grid rate, the stamp jitter (std and max deviation of the stamps from
    their median step), the gaps, the dropped short segments and the estimated delay."""
    signals = read_signals(bag, mapping)
    cols = [n for n in signals if not n.startswith("delay.")]
    ref = signals["theta2"][0]
    median_ns = float(np.median(np.diff(ref)))
    max_gap = mapping.max_gap_s if mapping.max_gap_s else DEFAULT_GAP_STEPS * median_ns * 1e-9
    rate = float(mapping.rate_hz) if mapping.rate_hz else publish_rate(ref, max_gap)
    step = 1.0 / rate
    t0_ns = max(int(signals[n][0][0]) for n in signals)
    t1_ns = min(int(signals[n][0][-1]) for n in signals)
    if t1_ns <= t0_ns:
        raise BagError(f"{bag}: the mapped topics do not overlap in time")
    # gaps of any mapped topic: (start, end) in seconds from t0
    gaps, seen = [], set()
    sources = dict(mapping.columns)
    if mapping.delay is not None:
        sources["delay.command"], sources["delay.response"] = mapping.delay
    for name, (stamps, _) in signals.items():
        if sources[name].topic in seen:
            continue
        seen.add(sources[name].topic)
        d = np.diff(stamps) * 1e-9
        for k in np.flatnonzero(d > max_gap):
            gaps.append(((stamps[k] - t0_ns) * 1e-9, (stamps[k + 1] - t0_ns) * 1e-9,
                         sources[name].topic))
    gaps.sort()
    span = (t1_ns - t0_ns) * 1e-9
    cuts, start = [], 0.0
    for g0, g1, _ in gaps:
        if g0 > start:
            cuts.append((start, g0))
        start = max(start, g1)
    if start < span:
        cuts.append((start, span))
    segments, dropped = [], []
    si = {n: to_si(n, mapping.columns[n], signals[n][1], params) for n in cols}
    for a, b in cuts:
        n = int(np.floor((b - a) * rate + 1e-9)) + 1
        if (n - 1) * step < MIN_SEGMENT_S:
            dropped.append([a, b])
            continue
        grid = a + step * np.arange(n)
        columns = {}
        for name in cols:
            ts = (signals[name][0] - t0_ns) * 1e-9
            columns[name] = np.interp(grid, ts, si[name])
        segments.append(Segment(t=step * np.arange(n), columns=columns,
                                start_s=t0_ns * 1e-9 + a))
    if not segments:
        raise BagError(f"{bag}: no gap-free stretch of at least {MIN_SEGMENT_S} s")
    dev = (np.diff(ref) - step * 1e9) * 1e-9
    dev = dev[np.abs(dev) < max_gap]
    report = {"bag": str(bag), "rate_hz": rate, "stamp": mapping.stamp,
              "messages": {n: int(len(signals[n][0])) for n in signals},
              "stamp_jitter_s": {"std": float(np.std(dev)), "max_abs": float(np.max(np.abs(dev)))
                                 if dev.size else 0.0},
              "max_gap_s": max_gap,
              "gaps": [{"start_s": g0, "end_s": g1, "topic": name} for g0, g1, name in gaps],
              "segments": [{"start_s": s.start_s, "duration_s": float(s.t[-1]),
                            "samples": int(len(s.t))} for s in segments],
              "dropped_segments_s": dropped, "delay": None}
    if mapping.delay is not None:
        c_ts, c_v = signals["delay.command"]
        r_ts, r_v = signals["delay.response"]
        lo, hi = max(c_ts[0], r_ts[0]), min(c_ts[-1], r_ts[-1])
        grid = np.arange(lo, hi, step * 1e9)
        if len(grid) < 10:
            raise BagError(f"{bag}: the delay's command and response topics barely overlap")
        command = np.interp(grid, c_ts, to_si("delay.command", mapping.delay[0], c_v, params))
        response = np.interp(grid, r_ts, to_si("delay.response", mapping.delay[1], r_v,
                                               params))
        report["delay"] = estimate_delay(command, response, rate)
    return segments, report


def convert_bag(bag, mapping_path, out, params) -> tuple[list, dict]:
    """Convert a bag to log CSVs: OUT (one segment) or OUT_seg1.csv, OUT_seg2.csv, ... (one
    per gap-free segment), each with its JSON sidecar (rate, units, the bag's hash, the
    mapping, the conversion report). Everything is converted before the first file is
    written. Returns (paths written, report)."""
    mapping = read_mapping(mapping_path)
    segments, report = convert(bag, mapping, params)
    root, ext = os.path.splitext(str(out))
    ext = ext or ".csv"
    paths = ([root + ext] if len(segments) == 1 else
             [f"{root}_seg{k + 1}{ext}" for k in range(len(segments))])
    digest = bag_sha256(bag)
    notes = [f"converted from the rosbag2 bag {bag} by fivebar convert"]
    if any("tau" in n and mapping.columns[n].unit in CURRENT_UNITS for n in mapping.columns):
        notes.append("torque from motor current (Kt x gear ratio x efficiency of the params)")
    for k, (path, seg) in enumerate(zip(paths, segments)):
        meta = {"source": "fivebar convert", "rate_hz": report["rate_hz"], "units": "SI",
                "bag": str(bag), "bag_sha256": digest, "segment": k + 1,
                "segments": len(segments), "start_stamp_s": seg.start_s,
                "mapping": mapping.to_dict(), "conversion": report, "notes": notes}
        write_log(path, {"t": seg.t, **seg.columns}, meta,
                  comment=f"fivebar convert: {bag} segment {k + 1} of {len(segments)}")
    report = report | {"files": paths}
    return paths, report


def expand_bags(paths, mapping_path, params, out_dir) -> tuple[list, list]:
    """The log CSVs for a list of inputs: CSVs as they are, each bag converted
    (``convert_bag``) into ``out_dir``/BAGNAME.csv (or its segments). Every bag is converted
    in memory and checked before the first is written. Returns (CSV paths, the bags'
    conversion reports)."""
    bags = [p for p in paths if is_bag(p)]
    if bags and mapping_path is None:
        raise BagError(f"{bags[0]}: a bag needs --mapping MAP.yaml (which topic and field "
                       "gives each log column)")
    if bags:
        mapping = read_mapping(mapping_path)
        for bag in bags:  # fail before anything is written
            convert(bag, mapping, params)
    out, reports = [], []
    for p in paths:
        if not is_bag(p):
            out.append(str(p))
            continue
        name = _bag_dir(p).name
        written, report = convert_bag(p, mapping_path, os.path.join(out_dir, name + ".csv"),
                                      params)
        out.extend(written)
        reports.append(report)
    return out, reports
