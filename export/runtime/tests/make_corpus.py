"""The loader's test data: tests/data/valid_{gains,plant,robot}.toml and the corpus
tests/corpus/*.toml with each file's expected code in tests/corpus/EXPECTED.

    python -m fivebar_jax.export.codegen            # rewrites these with the C schema files
    python export/runtime/tests/make_corpus.py          # only these
    python export/runtime/tests/make_corpus.py --check  # exit 1 if they are out of date

Each corpus file is a valid file with one defect. Two kinds:
  * the grammar's cases (syntax, encoding, schema, checksum, duplicates), written by hand;
  * the table's cases, one or more per key of fivebar_jax.spec.layout: the key missing, of the
    wrong type, NaN, just outside its range on either side, exactly on its bounds (valid), for
    the gain, plant and robot files; and one per rule of GAIN_RULES.
The expected code of a table case is the rule it breaks, stated here by construction (where
an earlier rule would see the edit first, the case says which and why), never computed by a
validator: both validators are tested against it. Files whose defect lies behind the
checksum get a fresh checksum (and robot.model_sha256 when they are meant to pass) so that the
loader reaches the rule the file is about. Deterministic: fixed provenance, no clock.
"""

from __future__ import annotations

import copy
import hashlib
import math
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
DATA = os.path.join(HERE, "data")
from fivebar_jax.spec import layout as _layout  # noqa: E402

GAINS = _layout.GAIN_FILE.schema
CORPUS = os.path.join(HERE, "corpus")

PROVENANCE = {"source_params_sha256": "0" * 64, "source_gains_sha256": "1" * 64,
              "created": "2026-01-01T00:00:00Z", "package_version": "0.1.0",
              "generator": "export/runtime/tests/make_corpus.py"}
ROBOT_NAME = "bench-fivebar"


def valid_sections():
    """(gain file, plant file, robot file) as {section: {key: value}}."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from fivebar_jax.control.ctc import ControllerConfig, Gains
    from fivebar_jax.export import gainfile as gfm
    from fivebar_jax.model.params import FiveBarParams

    params = FiveBarParams.virtual_robot()
    gf = gfm.make_gain_file(params, Gains.paper_hardware(), ControllerConfig(),
                            provenance=PROVENANCE, robot_name=ROBOT_NAME)
    gains = gfm.gain_file_sections(gf)
    plant = {"provenance": dict(PROVENANCE), **gfm.model_sections(params)}
    robot = {"robot": dict(gains["robot"])}
    return gains, plant, robot


def render(schema: str, sections: dict, rehash: bool = False) -> str:
    from fivebar_jax.export import gainfile as gfm
    from fivebar_jax.spec import layout

    if rehash and "robot" in sections and "model" in sections:
        sections = copy.deepcopy(sections)
        sections["robot"]["model_sha256"] = layout.model_sha256(sections)
    return gfm.render_sections(schema, sections)


def valid_texts() -> tuple[str, str, str]:
    from fivebar_jax.spec import layout

    g, p, r = valid_sections()
    return (render(layout.GAIN_FILE.schema, g), render(layout.PLANT_FILE.schema, p),
            render(layout.ROBOT_FILE.schema, r))


def body(text: str) -> str:
    return text[:text.index("\n[checksum]") + 1]


def restamp(b: str) -> str:
    return f'{b}[checksum]\nsha256 = "{hashlib.sha256(b.encode("latin-1")).hexdigest()}"\n'


def sub(text: str, old: str, new: str, stamp: bool = True) -> str:
    """Replace one line (or text) of the body; re-checksum unless stamp=False."""
    b = body(text)
    if old not in b:
        raise KeyError(f"make_corpus: {old!r} not in the valid file")
    b = b.replace(old, new, 1)
    if stamp:
        return restamp(b)
    return b + text[len(body(text)):]


def line_of(text: str, key: str) -> str:
    for line in text.splitlines():
        if line.startswith(key + " = "):
            return line
    raise KeyError(key)


def grammar_cases(g: str, p: str) -> list[tuple[str, str, str]]:
    """The grammar's cases, by hand: (file name, expected code, text)."""
    kp, kv, ki = (line_of(g, k) for k in ("kp", "kv", "ki"))
    cases = [
        ("valid_comments.toml", "FB_OK",
         sub(g, "[gains]\n", "# a comment line\n\n[gains]   # trailing comment\n")),
        ("valid_crlf.toml", "FB_OK", restamp(body(g).replace("\n", "\r\n"))),
        ("empty.toml", "FB_ERR_SCHEMA", ""),
        ("comments_only.toml", "FB_ERR_SCHEMA", "# nothing here\n\n"),
        ("wrong_schema.toml", "FB_ERR_SCHEMA",
         sub(g, f'schema = "{GAINS}"', 'schema = "fivebar-gains/9"')),
        ("schema_not_first.toml", "FB_ERR_SCHEMA",
         restamp(body(g).replace(f'schema = "{GAINS}"\n', "", 1).replace(
             "[controller]\n", f'[controller]\nschema = "{GAINS}"\n', 1))),
        ("gains_given_a_plant_file.toml", "FB_ERR_SCHEMA", p),
        ("unknown_section.toml", "FB_ERR_UNKNOWN_SECTION",
         sub(g, "[gains]\n", "[extras]\nnote = 1.0\n\n[gains]\n")),
        ("unknown_key.toml", "FB_ERR_UNKNOWN_KEY", sub(g, kp + "\n", kp + "\nkd = [1.0, 1.0]\n")),
        ("unknown_top_level_key.toml", "FB_ERR_UNKNOWN_KEY",
         sub(g, f'schema = "{GAINS}"\n', f'schema = "{GAINS}"\nversion = 1\n')),
        ("duplicate_key.toml", "FB_ERR_DUPLICATE_KEY", sub(g, kp + "\n", kp + "\n" + kp + "\n")),
        ("duplicate_section.toml", "FB_ERR_DUPLICATE_KEY",
         sub(g, "[limits]\n", "[gains]\n\n[limits]\n")),
        ("missing_key.toml", "FB_ERR_MISSING_KEY", sub(g, ki + "\n", "")),
        ("missing_section.toml", "FB_ERR_MISSING_KEY",
         restamp(body(g).replace(body(g)[body(g).index("[limits]"):body(g).index("[model]")], "",
                                 1))),
        ("wrong_type_string.toml", "FB_ERR_TYPE", sub(g, kp, 'kp = "100"')),
        ("wrong_array_length.toml", "FB_ERR_TYPE", sub(g, kp, "kp = [100.0]")),
        ("wrong_array_too_long.toml", "FB_ERR_TYPE",
         sub(g, kp, "kp = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]")),
        ("wrong_type_scalar_for_array.toml", "FB_ERR_TYPE", sub(g, kp, "kp = 100.0")),
        ("wrong_type_float_for_int.toml", "FB_ERR_TYPE",
         sub(g, "delay_ticks = 0", "delay_ticks = 0.0")),
        ("wrong_type_int_for_bool.toml", "FB_ERR_TYPE", sub(g, "quantize = true", "quantize = 1")),
        ("wrong_type_strings_in_array.toml", "FB_ERR_TYPE", sub(g, kp, 'kp = ["a", "b"]')),
        ("string_too_long.toml", "FB_ERR_TYPE",
         sub(g, line_of(g, "generator"), 'generator = "' + "x" * 100 + '"')),
        ("syntax_unterminated_string.toml", "FB_ERR_SYNTAX",
         sub(g, line_of(g, "created"), 'created = "2026-01-01')),
        ("syntax_no_equals.toml", "FB_ERR_SYNTAX", sub(g, kp, kp.replace(" = ", " "))),
        ("syntax_bad_number.toml", "FB_ERR_SYNTAX", sub(g, kp, "kp = [1.0.0, 100.0]")),
        ("syntax_unclosed_array.toml", "FB_ERR_SYNTAX", sub(g, kp, "kp = [100.0, 100.0")),
        ("syntax_bad_section.toml", "FB_ERR_SYNTAX", sub(g, "[gains]\n", "[gains\n")),
        ("syntax_text_after_value.toml", "FB_ERR_SYNTAX", sub(g, kp, kp + " extra")),
        # valid TOML, outside the subset the runtime reads
        ("syntax_hex_number.toml", "FB_ERR_SYNTAX", sub(g, kp, "kp = [0x64, 100.0]")),
        ("syntax_leading_zero.toml", "FB_ERR_SYNTAX", sub(g, kp, "kp = [0100.0, 100.0]")),
        ("syntax_escape_in_string.toml", "FB_ERR_SYNTAX",
         sub(g, line_of(g, "generator"), 'generator = "a\\tb"')),
        ("encoding_utf8.toml", "FB_ERR_ENCODING",
         sub(g, "[gains]\n", "# r\u00e9glage\n[gains]\n").encode("utf-8").decode("latin-1")),
        ("encoding_nul.toml", "FB_ERR_ENCODING", sub(g, "[gains]\n", "#\x00\n[gains]\n")),
        ("encoding_lone_cr.toml", "FB_ERR_ENCODING", sub(g, "[gains]\n", "#\r#\n[gains]\n")),
        ("checksum_mismatch.toml", "FB_ERR_CHECKSUM",
         sub(g, kp, kp.replace("100.0", "101.0", 1), stamp=False)),
        ("checksum_missing.toml", "FB_ERR_CHECKSUM", body(g)),
        ("checksum_malformed.toml", "FB_ERR_CHECKSUM",
         body(g) + '[checksum]\nsha256 = "not-a-digest"\n'),
        ("checksum_uppercase.toml", "FB_ERR_CHECKSUM",
         body(g) + g[len(body(g)):].replace(g[-66:-2], g[-66:-2].upper())),
        ("section_after_checksum.toml", "FB_ERR_CHECKSUM", g + "\n[notes]\nkp = [1.0, 1.0]\n"),
        ("nan_gain.toml", "FB_ERR_NONFINITE", sub(g, kp, "kp = [nan, 100.0]")),
        ("inf_mass.toml", "FB_ERR_NONFINITE",
         sub(g, line_of(g, "mass"), "mass = [inf, 0.196, 0.194, 0.079]")),
        ("negative_inf_gravity.toml", "FB_ERR_NONFINITE",
         sub(g, line_of(g, "gravity"), "gravity = [0.0, -inf]")),
        ("overflow_number.toml", "FB_ERR_NONFINITE", sub(g, kv, "kv = [1e999, 500.0]")),
        ("plant_gain_file.toml", "FB_ERR_SCHEMA", g),
        ("plant_unknown_section.toml", "FB_ERR_UNKNOWN_SECTION",
         sub(p, "[model]\n", "[gains]\nkp = [1.0, 1.0]\n\n[model]\n")),
        ("plant_unknown_key.toml", "FB_ERR_UNKNOWN_KEY",
         sub(p, "[model]\n", "[model]\nlink_count = 5\n")),
        ("plant_bad_checksum.toml", "FB_ERR_CHECKSUM",
         sub(p, line_of(p, "payload_mass"), "payload_mass = 0.5", stamp=False)),
        ("too_large.toml", "FB_ERR_TOO_LARGE",
         sub(g, "[gains]\n", ("#" + "x" * 99 + "\n") * 700 + "[gains]\n")),
    ]
    return cases


def _outside(key, side):
    """A value just outside key.range on ``side`` ("below"/"above"), of the key's kind."""
    rng = key.range
    if rng.allowed:
        x = (min(rng.allowed) - 1) if side == "below" else (max(rng.allowed) + 1)
    elif side == "below":
        x = rng.lo / 2 if rng.lo > 0 else rng.lo - max(1.0, abs(rng.lo)) if rng.lo < 0 else -1e-3
    else:
        x = rng.hi * 2 if rng.hi > 0 else rng.hi + 1.0
    if key.kind == "i":
        x = int(math.floor(x)) if side == "below" else int(math.ceil(x))
        if side == "below" and rng.allowed == () and x >= rng.lo:
            x = int(rng.lo) - 1
    return float(x) if key.kind == "f" else x


def _set(sections, section, key, value, element=0):
    """A copy with one value (element ``element`` of an array) replaced."""
    out = copy.deepcopy(sections)
    if isinstance(out[section][key], list):
        out[section][key][element] = value
    else:
        out[section][key] = value
    return out


# Edits an earlier rule sees first, or that need a companion edit to reach the range rule.
# (section, key, side) -> (expected code, the companion edits, why)
RANGE_EXCEPTIONS = {
    ("gains", "ki", "below"): ("FB_ERR_NONPOSITIVE_GAIN", {}, "ki < 0: the sign rule"),
    # kv kp > ki must hold for the range rule to see a small kp or kv: ki = 0 (PD)
    ("gains", "kp", "below"): ("FB_ERR_INVALID_VALUE", {("gains", "ki"): 0.0}, "PD loop"),
    ("gains", "kv", "below"): ("FB_ERR_INVALID_VALUE", {("gains", "ki"): 0.0}, "PD loop"),
    # a large ki needs kv kp larger still: both at their upper bounds
    ("gains", "ki", "above"): ("FB_ERR_INVALID_VALUE",
                               {("gains", "kp"): None, ("gains", "kv"): None}, "kv kp > ki"),
    ("actuators", "torque_limit", "above"): ("FB_ERR_LIMIT_EXCEEDS_ACTUATOR", {}, "rating"),
    ("limits", "max_velocity", "above"): ("FB_ERR_LIMIT_EXCEEDS_ACTUATOR", {}, "rating"),
}
# Bounds that are valid in the range rule but break a later one: no on-bound case.
NO_BOUND_CASE = {("gains",), ("controller",), ("actuators", "torque_limit", "hi"),
                 ("limits", "max_velocity", "hi"), ("model", "lengths", "hi"),
                 ("drive", "latency", "hi")}  # 10 ms: more than a period at 1 kHz


def table_cases(file_layout, sections, prefix: str) -> list[tuple[str, str, str]]:
    """One case per key and defect of the table: missing (valid for a key with a default),
    wrong type, NaN, below and above its range, on its bounds. A section ``sections`` lacks
    (all its keys optional) is added at its defaults for its own keys' cases."""
    from fivebar_jax.export import gainfile as gfm

    schema = file_layout.schema
    cases = []
    full = gfm.with_defaults(sections, file_layout)
    given = sections
    for section, key in file_layout.keys():
        sec, name = section.name, key.name
        sections = given if sec in given else {**given, sec: full[sec]}
        stem = f"{prefix}{sec}.{name}"
        text = render(schema, sections)
        line = line_of_section(text, sec, name)
        cases.append((f"{stem}.missing.toml",
                      "FB_OK" if key.default is not None else "FB_ERR_MISSING_KEY",
                      sub(text, line + "\n", "")))
        wrong = {"f": '"1.0"', "i": "1.5", "b": "1", "s": "1.0"}[key.kind]
        if key.count:
            wrong = "[1.0]" if key.kind in "fi" else wrong
        cases.append((f"{stem}.type.toml", "FB_ERR_TYPE", sub(text, line, f"{name} = {wrong}")))
        if key.kind == "f":
            cases.append((f"{stem}.nan.toml", "FB_ERR_NONFINITE",
                          render(schema, _set(sections, sec, name, float("nan")))))
        if key.range is None:
            continue
        for side in ("below", "above"):
            code, companions, _why = RANGE_EXCEPTIONS.get(
                (sec, name, side), ("FB_ERR_INVALID_VALUE", {}, ""))
            if code not in {r.code for r in file_layout.rules}:  # e.g. no rating rule
                code, companions = "FB_ERR_INVALID_VALUE", {}
            edited = _set(sections, sec, name, _outside(key, side))
            for (csec, ckey), value in companions.items():
                if value is None:
                    value = file_layout.section(csec).keys[
                        [k.name for k in file_layout.section(csec).keys].index(ckey)].range.hi
                edited = _set(edited, csec, ckey, value)
            cases.append((f"{stem}.{side}.toml", code, render(schema, edited)))
        if key.range.allowed:
            continue
        for bound in ("lo", "hi"):
            if (sec,) in NO_BOUND_CASE or (sec, name, bound) in NO_BOUND_CASE:
                continue
            value = getattr(key.range, bound)
            value = float(value) if key.kind == "f" else int(value)
            edited = _set(sections, sec, name, value)
            cases.append((f"{stem}.at_{bound}.toml", "FB_OK",
                          render(schema, edited, rehash=True)))
    return cases


def rule_cases(g: dict) -> list[tuple[str, str, str]]:
    """One or more cases per rule of GAIN_RULES that the table cases do not reach."""
    from fivebar_jax.spec import layout

    schema = layout.GAIN_FILE.schema
    gains = lambda kp, kv, ki: {**g, "gains": {"kp": kp, "kv": kv, "ki": ki}}  # noqa: E731
    ctl = lambda **kw: {**g, "controller": {**g["controller"], **kw}}  # noqa: E731
    act = lambda **kw: {**g, "actuators": {**g["actuators"], **kw}}  # noqa: E731
    lim = lambda **kw: {**g, "limits": {**g["limits"], **kw}}  # noqa: E731
    robot = lambda **kw: {**g, "robot": {**g["robot"], **kw}}  # noqa: E731
    drive = lambda latency, tc: {**g, "drive": {"latency": latency,  # noqa: E731
                                                "current_time_constant": tc}}
    return [(f"rule.{name}", code, render(schema, sections, rehash=rehash))
            for name, code, sections, rehash in [
        ("zero_kp.toml", "FB_ERR_NONPOSITIVE_GAIN", gains([0.0, 100.0], [500.0] * 2, [10.0] * 2),
         False),
        ("negative_kv.toml", "FB_ERR_NONPOSITIVE_GAIN", gains([100.0] * 2, [500.0, -500.0],
                                                             [10.0] * 2), False),
        ("unstable_gains.toml", "FB_ERR_UNSTABLE_GAINS", gains([1.0] * 2, [1.0] * 2, [10.0, 0.5]),
         False),
        ("unstable_boundary.toml", "FB_ERR_UNSTABLE_GAINS",
         gains([100.0] * 2, [500.0, 2.0], [10.0, 200.0]), False),  # kv kp = ki
        ("torque_limit_beyond_rating.toml", "FB_ERR_LIMIT_EXCEEDS_ACTUATOR",
         act(torque_limit=[1.7, 1.71]), False),
        ("torque_limit_just_beyond_rating.toml", "FB_ERR_LIMIT_EXCEEDS_ACTUATOR",
         act(torque_limit=[1.7, 1.7000034]), False),
        # 1.7 through float32: within the 1 ppm tolerance
        ("valid_float32_torque_limit.toml", "FB_OK", act(torque_limit=[1.7000000476837158, 1.7]),
         True),
        ("velocity_limit_beyond_rating.toml", "FB_ERR_LIMIT_EXCEEDS_ACTUATOR",
         lim(max_velocity=[20.0, 9.0]), False),
        # issue 19's attack values
        ("gain_1e300.toml", "FB_ERR_INVALID_VALUE", gains([1e300, 100.0], [1e300, 500.0],
                                                          [10.0] * 2), False),
        ("subnormal_kp.toml", "FB_ERR_INVALID_VALUE", gains([5e-324, 100.0], [500.0] * 2,
                                                            [0.0, 10.0]), False),
        ("singularity_margin_1e-300.toml", "FB_ERR_INVALID_VALUE",
         lim(singularity_margin=1e-300), False),
        ("mass_1e6.toml", "FB_ERR_INVALID_VALUE",
         {**g, "model": {**g["model"], "mass": [1e6, 0.196, 0.194, 0.079]}}, False),
        ("link_1nm.toml", "FB_ERR_INVALID_VALUE",
         {**g, "model": {**g["model"], "lengths": [0.2, 1e-9, 0.3, 0.3, 0.15]}}, False),
        ("gravity_1e6.toml", "FB_ERR_INVALID_VALUE",
         {**g, "model": {**g["model"], "gravity": [0.0, -1e6]}}, False),
        ("geometry.toml", "FB_ERR_INVALID_VALUE",
         {**g, "model": {**g["model"], "lengths": [1.5, 0.15, 0.3, 0.3, 0.15]}}, False),
        ("saturate_false.toml", "FB_ERR_SATURATION_OFF", ctl(saturate=False), False),
        ("rate_100_tuned_1000.toml", "FB_ERR_RATE_MISMATCH", ctl(rate_hz=100.0), False),
        ("tuned_rate_differs.toml", "FB_ERR_RATE_MISMATCH", ctl(tuned_rate_hz=999.0), False),
        # continuous-stable (kv kp >> ki) but kv dt = 3 > 2: the discrete loop diverges
        ("sampled_data_unstable.toml", "FB_ERR_SAMPLED_DATA_UNSTABLE",
         gains([100.0] * 2, [3000.0, 500.0], [10.0] * 2), False),
        # stable at 1 kHz, unstable at 100 Hz (tuned there too: only the discrete rule sees it)
        ("sampled_data_unstable_at_100hz.toml", "FB_ERR_SAMPLED_DATA_UNSTABLE",
         ctl(rate_hz=100.0, tuned_rate_hz=100.0), False),
        ("sampled_data_unstable_with_delay.toml", "FB_ERR_SAMPLED_DATA_UNSTABLE",
         {**ctl(delay_ticks=1), "gains": {"kp": [100.0] * 2, "kv": [1200.0, 500.0],
                                          "ki": [10.0] * 2}}, False),
        # issue 18/19: the drive in the sampled-data rule. kv 1000 is stable at 1 kHz without
        # latency, unstable with 0.9 of a tick of it
        ("sampled_data_stable_without_latency.toml", "FB_OK",
         gains([100.0] * 2, [1000.0, 500.0], [10.0] * 2), True),
        ("sampled_data_unstable_with_latency.toml", "FB_ERR_SAMPLED_DATA_UNSTABLE",
         {**drive(0.0009, [0.0, 0.0]), "gains": {"kp": [100.0] * 2, "kv": [1000.0, 500.0],
                                                 "ki": [10.0] * 2}}, False),
        ("valid_drive.toml", "FB_OK", drive(0.0002, [0.0005, 0.0003]), False),
        ("drive_latency_beyond_period.toml", "FB_ERR_INVALID_VALUE", drive(0.0015, [0.0, 0.0]),
         False),
        ("drive_latency_beyond_period_at_100hz.toml", "FB_OK",
         {**drive(0.0015, [0.0, 0.0]), "controller": {**g["controller"], "rate_hz": 100.0,
                                                      "tuned_rate_hz": 100.0},
          "gains": {"kp": [100.0] * 2, "kv": [20.0] * 2, "ki": [10.0] * 2}}, False),
        ("pd_gains.toml", "FB_OK", gains([400.0] * 2, [40.0] * 2, [0.0] * 2), True),
        ("filtered_velocity.toml", "FB_OK", ctl(velocity_cutoff_hz=100.0), True),
        ("model_hash_stale.toml", "FB_ERR_MODEL_HASH",
         {**g, "model": {**g["model"], "payload_mass": 0.5}}, False),
        ("model_hash_other.toml", "FB_ERR_MODEL_HASH", robot(model_sha256="a" * 64), False),
        ("robot_name_empty.toml", "FB_ERR_INVALID_VALUE", robot(name=""), False),
        ("robot_name_space.toml", "FB_ERR_INVALID_VALUE", robot(name="my robot"), False),
        ("robot_hash_malformed.toml", "FB_ERR_INVALID_VALUE", robot(model_sha256="xyz"), False),
    ]]


def line_of_section(text: str, section: str, key: str) -> str:
    """The line of ``key`` inside [section]."""
    inside = False
    for line in text.splitlines():
        if line.startswith("["):
            inside = line == f"[{section}]"
        elif inside and line.startswith(key + " = "):
            return line
    raise KeyError(f"{section}.{key}")


def corpus(g: str, p: str, r: str) -> list[tuple[str, str, str]]:
    """(file name, expected code, text) of every corpus file."""
    from fivebar_jax.spec import layout

    gs, ps, rs = valid_sections()
    return (grammar_cases(g, p) + rule_cases(gs)
            + table_cases(layout.GAIN_FILE, gs, "")
            + table_cases(layout.PLANT_FILE, ps, "plant_")
            + table_cases(layout.ROBOT_FILE, rs, "robot_")
            + [("plant_valid.toml", "FB_OK", p), ("robot_valid.toml", "FB_OK", r),
               ("robot_gain_file.toml", "FB_ERR_SCHEMA", g)])


def generate() -> dict[str, str]:
    g, p, r = valid_texts()
    files = {os.path.join(DATA, "valid_gains.toml"): g, os.path.join(DATA, "valid_plant.toml"): p,
             os.path.join(DATA, "valid_robot.toml"): r}
    manifest = ["# file  expected fb_status (written by make_corpus.py; plant_*: a plant file, "
                "robot_*: a robot file, else a gain file)"]
    names = set()
    for name, code, text in corpus(g, p, r):
        assert name not in names, name
        names.add(name)
        files[os.path.join(CORPUS, name)] = text
        manifest.append(f"{name} {code}")
    files[os.path.join(CORPUS, "EXPECTED")] = "\n".join(manifest) + "\n"
    return files


def main(argv) -> int:
    files = generate()
    if "--check" in argv:
        stale = [path for path, text in files.items()
                 if not os.path.exists(path) or open(path, "rb").read() != text.encode("latin-1")]
        for path in stale:
            print(f"out of date: {path}")
        return 1 if stale else 0
    os.makedirs(DATA, exist_ok=True)
    os.makedirs(CORPUS, exist_ok=True)
    for path, text in files.items():
        with open(path, "wb") as f:
            f.write(text.encode("latin-1"))
    print(f"wrote {len(files)} files under {HERE}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
