"""One self-contained HTML report of a run folder (what ``fivebar report RUN_DIR`` and the
pipeline's last step write).

Everything is inside the one file, so it opens offline and can be sent as it is: every stage's
numbers from its JSON summary, the figures (PNG, inline as base64), an animation of the robot
following the path (``plots.animation``, inline), the SHA-256 of every file in the folder and
every hash the summaries record about their inputs (logs, params, gains, trajectory files,
bags), the warnings the summaries call for, and for a Monte Carlo run with ``--spec`` the
probability of meeting the spec with its interval, as the section's first line.

Stages are recognised by file name, anywhere under RUN_DIR: ``pipeline.json``,
``*.report.json`` (identify), ``summary.json`` / ``*_summary.json`` (simulate, tune,
montecarlo, sweep, export, excitation), ``gains*.json`` (tune), ``run.json`` next to a
``run.csv`` (the C runtime's statistics).
"""

from __future__ import annotations

import base64
import datetime
import hashlib
import html
import json
import os

import numpy as np

STAGE_ORDER = ("pipeline", "logs", "simulate", "identify", "excitation", "tune", "sweep",
               "montecarlo", "export", "runtime")  # the pipeline's data flow
MAX_LIST = 8  # longer numeric lists are summarised, not listed
MAX_TEXT = 160
SKIP_KEYS = {"rows", "loss_history", "history", "samples", "abs_error", "t", "base_combinations",
             "model_params_values", "plant_params", "model_params", "tuned", "envelope"}
CSS = """body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}
h1{font-size:1.5em}h2{font-size:1.2em;border-bottom:1px solid #ccc;margin-top:2em}
table{border-collapse:collapse;font-size:0.85em;margin:0.5em 0}
td,th{border:1px solid #ddd;padding:2px 6px;text-align:left;vertical-align:top}
td.n{font-family:monospace;text-align:right}code{font-size:0.85em}
.warn{background:#fff3cd;border:1px solid #e0c36a;padding:0.5em 1em}
.ok{background:#e8f5e9;border:1px solid #9c9;padding:0.5em 1em}
img{max-width:100%;border:1px solid #eee;margin:4px 0}
.headline{font-weight:bold;font-size:1.05em}"""


def _fmt(v) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.5g}"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    s = str(v)
    return s if len(s) <= MAX_TEXT else s[:MAX_TEXT] + "..."


def _numeric_list(v) -> bool:
    return isinstance(v, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                       for x in v)


def flatten(d, prefix="") -> list:
    """(key path, value) rows of a JSON summary: numbers, booleans, short strings, short
    numeric lists; long lists as their length, min and max; bulky keys (SKIP_KEYS) left out."""
    rows = []
    if isinstance(d, dict):
        for k, v in d.items():
            if k in SKIP_KEYS:
                continue
            rows += flatten(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(d, list) and d and all(isinstance(x, dict) for x in d) and len(d) <= 16:
        for i, x in enumerate(d):
            rows += flatten(x, f"{prefix}[{i}]")
    elif _numeric_list(d):
        if len(d) <= MAX_LIST:
            rows.append((prefix, d))
        elif d:
            rows.append((prefix, f"{len(d)} values, min {min(d):.5g}, max {max(d):.5g}"))
    elif isinstance(d, list):
        if len(d) <= MAX_LIST and all(not isinstance(x, (dict, list)) for x in d):
            rows.append((prefix, d))
    else:
        rows.append((prefix, d))
    return rows


def spec_headline(d) -> str | None:
    """The Monte Carlo probability of meeting the user's spec, as one sentence, from a
    summary's ``spec`` (``fivebar montecarlo --spec``; docs/formats.md); None when the
    summary has none (or it lacks a key the sentence needs)."""
    sp = d.get("spec") if isinstance(d, dict) else None
    if not isinstance(sp, dict):
        return None
    try:
        lo, hi = (float(x) for x in sp["interval"])
        bounds = ", ".join(f"{k} <= {float(b['bound']):g} {b['unit']}"
                           for k, b in sp["spec"].items())
        return (f"P(meeting the spec: {bounds}) = {100 * float(sp['p']):.2f} % "
                f"({int(sp['n_meeting'])} of {int(sp['n'])} rollouts); "
                f"{100 * float(sp['confidence']):g} % interval {100 * lo:.2f} to "
                f"{100 * hi:.2f} % ({sp.get('method', 'clopper-pearson')})")
    except (KeyError, TypeError, ValueError, AttributeError):
        return None


def _sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def recorded_hashes(d, prefix="") -> list:
    """(key path, hash, the path recorded beside it or '') of every *sha256* key."""
    out = []
    if isinstance(d, dict):
        for k, v in d.items():
            key = f"{prefix}.{k}" if prefix else str(k)
            if "sha256" in str(k) and isinstance(v, str) and v:
                out.append((key, v, str(d.get("path") or d.get("bag") or "")))
            else:
                out += recorded_hashes(v, key)
    elif isinstance(d, list):
        for i, x in enumerate(d):
            out += recorded_hashes(x, f"{prefix}[{i}]")
    return out


def _kind(name: str, folder_files) -> str | None:
    if name == "pipeline.json":
        return "pipeline"
    if name.endswith(".report.json"):
        return "identify"
    if name == "summary.json" or name.endswith("_summary.json") or name.endswith(
            ".summary.json"):
        return "summary"
    if name.startswith("gains") and name.endswith(".json"):
        return "gains"
    if name == "run.json" and "run.csv" in folder_files:
        return "runtime"
    return None


def _warnings(kind, rel, d) -> list:
    """What a summary calls for a person to look at (one line each)."""
    w = []
    if not isinstance(d, dict):
        return w
    if kind == "identify":
        method = d.get("method")
        bad = (d.get("consistency_violations") or {}).get(method) or []
        if bad:
            w.append(f"{rel}: the {method} estimate is physically inconsistent ({bad[0]})")
        cond = d.get("condition_number")
        if isinstance(cond, (int, float)) and cond > 1e4:
            w.append(f"{rel}: condition number {cond:.3g}: the logs excite the parameters "
                     "poorly (longer or richer motion)")
        for path, notes in (d.get("notes") or {}).items():
            for n in notes:
                w.append(f"{rel}: {os.path.basename(path)}: {n}")
    if kind == "runtime":
        if d.get("fault", "none") != "none":
            w.append(f"{rel}: the runtime entered its safe state ({d.get('fault')} at tick "
                     f"{d.get('fault_tick')})")
        loop = d.get("loop") or {}
        if loop.get("overruns"):
            w.append(f"{rel}: {loop['overruns']} tick overruns")
    stats = d.get("statistics") if isinstance(d.get("statistics"), dict) else None
    if stats and stats.get("failure_rate"):
        w.append(f"{rel}: Monte Carlo failure rate {100 * stats['failure_rate']:.3g} %")
    ev = d.get("evaluation") if isinstance(d.get("evaluation"), dict) else None
    if ev and kind != "gains":  # (the gains JSON repeats tune's summary)
        sat = (ev.get("saturated_ticks") or {}).get("tuned")
        if _numeric_list(sat) and max(sat) > 0:
            w.append(f"{rel}: the tuned gains saturate the torque (at most {int(max(sat))} "
                     "tick(s) per reference)")
    for key in ("warnings",):
        if isinstance(d.get(key), list):
            w += [f"{rel}: {x}" for x in d[key]]
    return w


def collect_run(run_dir) -> dict:
    """Everything the report shows, from the files under ``run_dir``: sections (one per JSON
    summary: kind, file, numbers, figures of its folder), files (path, bytes, sha256),
    recorded hashes, warnings."""
    run_dir = os.path.abspath(str(run_dir))
    if not os.path.isdir(run_dir):
        raise ValueError(f"{run_dir}: not a folder")
    sections, files, hashes, warnings, figures_by_dir = [], [], [], [], {}
    for folder, dirs, names in os.walk(run_dir):
        dirs[:] = sorted(d for d in dirs if not d.startswith(".") and d != "rt-build"
                         and not d.startswith("CMakeFiles"))
        for name in sorted(names):
            path = os.path.join(folder, name)
            rel = os.path.relpath(path, run_dir)
            if name.startswith(".") or name.startswith("report"):
                continue
            if not os.path.isfile(path):  # a FIFO would block every read below
                warnings.append(f"{rel}: not a regular file, left out")
                continue
            if name.endswith(".png"):
                figures_by_dir.setdefault(folder, []).append(path)
                continue
            files.append({"path": rel, "bytes": os.path.getsize(path), "sha256": _sha256(path)})
            kind = _kind(name, names)
            if kind is None and not name.endswith(".json"):
                continue
            try:
                with open(path) as f:
                    d = json.load(f)
            except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
                warnings.append(f"{rel}: unreadable JSON ({exc})")
                continue
            hashes += [(rel, *h) for h in recorded_hashes(d)]
            if kind is None:
                continue
            if kind == "pipeline":
                d = {"seconds": d.get("seconds")}
            sections.append({"kind": kind, "file": rel, "folder": folder,
                             "numbers": flatten(d), "headline": spec_headline(d)})
            warnings += _warnings(kind, rel, d)
    def order(sec):
        top = sec["file"].split(os.sep)[0] if os.sep in sec["file"] else sec["kind"]
        return (STAGE_ORDER.index(top) if top in STAGE_ORDER else len(STAGE_ORDER),
                sec["file"])

    sections.sort(key=order)
    for s in sections:  # each folder's figures go with its first section
        s["figures"] = figures_by_dir.pop(s["folder"], [])
        top = s["file"].split(os.sep)[0]
        if s["kind"] == "summary" and os.sep in s["file"]:
            s["kind"] = top
    for folder in sorted(figures_by_dir):  # e.g. identify/params_plots/: to identify
        owner = [s for s in sections if folder.startswith(s["folder"] + os.sep)]
        if owner:
            max(owner, key=lambda s: len(s["folder"]))["figures"] += figures_by_dir.pop(folder)
    loose = [p for v in figures_by_dir.values() for p in v]
    if loose:
        sections.append({"kind": "figures", "file": "(figures)", "folder": run_dir,
                         "numbers": [], "figures": loose})
    if not sections:
        warnings.append(f"{run_dir}: no stage summaries found")
    return {"run_dir": run_dir, "sections": sections, "files": files, "hashes": hashes,
            "warnings": warnings}


def find_motion(run_dir):
    """(log CSV path, its columns) of the run to animate: the runtime's run.csv first, then a
    log with a reference (``log.csv`` of simulate, the logs), or (None, None)."""
    candidates = []
    for folder, dirs, names in os.walk(run_dir):
        dirs[:] = sorted(d for d in dirs if d != "rt-build" and not d.startswith("."))
        for name in sorted(names):
            if name.endswith(".csv") and os.path.isfile(os.path.join(folder, name)):
                rank = 0 if name == "run.csv" else 1 if name == "log.csv" else 2
                candidates.append((rank, os.path.join(folder, name)))
    for _, path in sorted(candidates):
        cols = _read_csv(path)
        if cols and {"t", "theta2", "theta5"} <= set(cols):
            return path, cols
    return None, None


def _read_csv(path):
    try:
        with open(path) as f:
            lines = [ln for ln in f.read().splitlines() if ln.strip() and not ln.startswith("#")]
        header = lines[0].split(",")
        if len(lines) < 3:  # a header and fewer than two rows: nothing to animate
            return None
        data = np.loadtxt(lines[1:], delimiter=",", ndmin=2)
    except (OSError, ValueError, IndexError):
        return None
    if data.shape[1] != len(header):
        return None
    return {name: data[:, i] for i, name in enumerate(header)}


def params_for(run_dir, log_path):
    """(FiveBarParams, where from) to draw the robot: an identified params.json in the run,
    else the log's sidecar (plant_params / model_params), else the paper's robot."""
    from fivebar_jax.io.files import load_json_input
    from fivebar_jax.io.params_json import load_params, params_from_dict
    from fivebar_jax.model.params import FiveBarParams

    for folder, _, names in sorted(os.walk(run_dir)):
        rel = os.path.relpath(folder, run_dir)
        if rel != "." and any(part.startswith(".") for part in rel.split(os.sep)):
            continue  # e.g. a command's temporary folder
        if "params.json" in names:
            path = os.path.join(folder, "params.json")
            try:
                return load_params(path), os.path.relpath(path, run_dir)
            except ValueError:
                pass
    if log_path:
        side = os.path.splitext(log_path)[0] + ".json"
        try:
            meta, _ = load_json_input(side)  # a regular file only: a FIFO would block
            for key in ("plant_params", "model_params"):
                if isinstance(meta, dict) and isinstance(meta.get(key), dict):
                    return params_from_dict(meta[key]), f"{os.path.relpath(side, run_dir)} " \
                                                        f"({key})"
        except (OSError, ValueError):
            pass
    return FiveBarParams.paper(), "the paper's robot (no params in the run)"


def _img(path_or_bytes, mime="image/png", alt="") -> str:
    raw = path_or_bytes if isinstance(path_or_bytes, bytes) else open(path_or_bytes, "rb").read()
    b64 = base64.b64encode(raw).decode("ascii")
    if mime.startswith("video/"):
        return f'<video controls loop autoplay muted src="data:{mime};base64,{b64}"></video>'
    return f'<img alt="{html.escape(alt)}" src="data:{mime};base64,{b64}">'


def render_html(run: dict, animation_path=None, animation_note="") -> str:
    """The report as one HTML string (no external references)."""
    from fivebar_jax.io.outputs import final_path

    e = html.escape
    run_dir = final_path(run["run_dir"])  # where the folder will be, when it is being written
    out = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
           f"<title>fivebar report: {e(os.path.basename(run_dir))}</title>",
           f"<style>{CSS}</style></head><body>",
           f"<h1>fivebar report: {e(run_dir)}</h1>",
           f"<p>Written {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC "
           f"from {len(run['sections'])} summaries and {len(run['files'])} files. Errors "
           "named rms_error / max_error are of the true joint angle (tune, Monte Carlo, "
           "simulate); the C runtime's statistics (run.json) are of the encoder reading "
           "the controller sees (*_error_encoder_reading_rad).</p>"]
    if run["warnings"]:
        out.append('<div class="warn"><b>Warnings</b><ul>'
                   + "".join(f"<li>{e(w)}</li>" for w in run["warnings"]) + "</ul></div>")
    else:
        out.append('<div class="ok">No warnings.</div>')
    if animation_path:
        mime = "video/mp4" if str(animation_path).endswith(".mp4") else "image/gif"
        out.append("<h2>The robot following the path</h2>")
        out.append(f"<p>{e(animation_note)}</p>" + _img(animation_path, mime, "animation"))
    for s in run["sections"]:
        out.append(f"<h2>{e(s['kind'])}: <code>{e(s['file'])}</code></h2>")
        if s.get("headline"):
            out.append(f'<p class="headline">{e(s["headline"])}</p>')
        if s["numbers"]:
            out.append("<table><tr><th>quantity</th><th>value</th></tr>" + "".join(
                f"<tr><td>{e(k)}</td><td class=\"n\">{e(_fmt(v))}</td></tr>"
                for k, v in s["numbers"]) + "</table>")
        for fig in s["figures"]:
            rel = os.path.relpath(fig, run["run_dir"])
            out.append(f"<p><code>{e(rel)}</code><br>{_img(fig, alt=rel)}</p>")
    out.append("<h2>Inputs and outputs: SHA-256</h2><table><tr><th>file</th><th>bytes</th>"
               "<th>sha256</th></tr>" + "".join(
                   f"<tr><td>{e(f['path'])}</td><td class=\"n\">{f['bytes']}</td>"
                   f"<td><code>{f['sha256']}</code></td></tr>" for f in run["files"])
               + "</table>")
    if run["hashes"]:
        out.append("<h2>Hashes the summaries record</h2><table><tr><th>in</th><th>key</th>"
                   "<th>file</th><th>sha256</th></tr>" + "".join(
                       f"<tr><td>{e(src)}</td><td>{e(key)}</td><td>{e(path)}</td>"
                       f"<td><code>{e(h)}</code></td></tr>" for src, key, h, path in
                       run["hashes"]) + "</table>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"


def write_report(run_dir, out=None, animation: str | None = "gif") -> dict:
    """Write RUN_DIR/report.html (or ``out``) and the animation (report_animation.gif, or
    .mp4 with animation="mp4"; None: no animation) and return {"html", "animation",
    "warnings", "sections"}. The HTML is written last, atomically."""
    from fivebar_jax.io.atomic import write_text_atomic
    from fivebar_jax.plots.animation import animate_robot

    run = collect_run(run_dir)
    out = os.path.join(run["run_dir"], "report.html") if out is None else str(out)
    anim_path, note = None, ""
    if animation is not None:
        log, cols = find_motion(run["run_dir"])
        if log is None:
            run["warnings"].append("no log with theta2, theta5 found: no animation")
        else:
            params, source = params_for(run["run_dir"], log)
            theta = np.column_stack([cols["theta2"], cols["theta5"]])
            ref = (np.column_stack([cols["theta2_ref"], cols["theta5_ref"]])
                   if {"theta2_ref", "theta5_ref"} <= set(cols) else None)
            anim_path = os.path.splitext(out)[0] + "_animation." + animation
            animate_robot(anim_path, params, cols["t"], theta, ref,
                          title=os.path.relpath(log, run["run_dir"]))
            note = (f"{os.path.relpath(log, run['run_dir'])}: the logged joint angles drawn "
                    f"by forward kinematics of {source}; dashed: the reference path.")
    write_text_atomic(out, render_html(run, anim_path, note))
    return {"html": out, "animation": anim_path, "warnings": run["warnings"],
            "sections": [s["file"] for s in run["sections"]]}
