"""Write the loader's test data: tests/data/valid_gains.toml, tests/data/valid_plant.toml and the
corpus of malformed files tests/corpus/*.toml with their expected codes in tests/corpus/EXPECTED.

    python export/runtime/tests/make_corpus.py          # rewrite the files
    python export/runtime/tests/make_corpus.py --check  # exit 1 if they are out of date

Each corpus file is the valid file with one defect. Files whose defect lies behind the checksum
(NaN, gains, limits, ranges) get a fresh checksum, so that the loader reaches the check that
the file is about. Deterministic: fixed provenance, no clock.
"""

from __future__ import annotations

import hashlib
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
DATA = os.path.join(HERE, "data")
CORPUS = os.path.join(HERE, "corpus")

PROVENANCE = {"source_params_sha256": "0" * 64, "source_gains_sha256": "1" * 64,
              "created": "2026-01-01T00:00:00Z", "package_version": "0.1.0",
              "generator": "export/runtime/tests/make_corpus.py"}


def valid_texts() -> tuple[str, str]:
    import jax

    jax.config.update("jax_enable_x64", True)
    from fivebar_jax.control.ctc import ControllerConfig, Gains
    from fivebar_jax.export import gainfile as gfm
    from fivebar_jax.model.params import FiveBarParams
    from fivebar_jax.io.params_json import params_to_dict

    params = FiveBarParams.virtual_robot()
    gf = gfm.make_gain_file(params, Gains.paper_hardware(), ControllerConfig(),
                            provenance=PROVENANCE)
    gains_text = gfm.render_gain_file(gf)
    plant = params_to_dict(params)
    sections = {"provenance": PROVENANCE,
                "model": {k: plant[k] for k in ("lengths", "mass", "inertia", "com_distance",
                                                "com_angle", "payload_mass", "gravity")}
                | {"working_mode": plant["working_mode"],
                   "assembly_mode": plant["assembly_mode"]},
                "actuators": plant["actuators"]}
    plant_text = gfm.render_sections(gfm.PLANT_SCHEMA, sections)
    return gains_text, plant_text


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


def corpus(g: str, p: str) -> list[tuple[str, str, str]]:
    """(file name, expected code, text)."""
    kp, kv, ki = (line_of(g, k) for k in ("kp", "kv", "ki"))
    cases = [
        ("valid_comments.toml", "FB_OK",
         sub(g, "[gains]\n", "# a comment line\n\n[gains]   # trailing comment\n")),
        ("valid_crlf.toml", "FB_OK", restamp(body(g).replace("\n", "\r\n"))),
        ("empty.toml", "FB_ERR_SCHEMA", ""),
        ("comments_only.toml", "FB_ERR_SCHEMA", "# nothing here\n\n"),
        ("wrong_schema.toml", "FB_ERR_SCHEMA",
         sub(g, 'schema = "fivebar-gains/1"', 'schema = "fivebar-gains/2"')),
        ("schema_not_first.toml", "FB_ERR_SCHEMA",
         restamp(body(g).replace('schema = "fivebar-gains/1"\n', "", 1).replace(
             "[controller]\n", '[controller]\nschema = "fivebar-gains/1"\n', 1))),
        ("gains_given_a_plant_file.toml", "FB_ERR_SCHEMA", p),
        ("unknown_section.toml", "FB_ERR_UNKNOWN_SECTION",
         sub(g, "[gains]\n", "[extras]\nnote = 1.0\n\n[gains]\n")),
        ("unknown_key.toml", "FB_ERR_UNKNOWN_KEY", sub(g, kp + "\n", kp + "\nkd = [1.0, 1.0]\n")),
        ("unknown_top_level_key.toml", "FB_ERR_UNKNOWN_KEY",
         sub(g, 'schema = "fivebar-gains/1"\n', 'schema = "fivebar-gains/1"\nversion = 1\n')),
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
        ("zero_kp.toml", "FB_ERR_NONPOSITIVE_GAIN", sub(g, kp, "kp = [0.0, 100.0]")),
        ("negative_kv.toml", "FB_ERR_NONPOSITIVE_GAIN", sub(g, kv, "kv = [500.0, -500.0]")),
        ("negative_ki.toml", "FB_ERR_NONPOSITIVE_GAIN", sub(g, ki, "ki = [-1.0, 10.0]")),
        ("unstable_gains.toml", "FB_ERR_UNSTABLE_GAINS",
         sub(sub(sub(g, kp, "kp = [1.0, 1.0]"), kv, "kv = [1.0, 1.0]"), ki, "ki = [10.0, 0.5]")),
        ("unstable_boundary.toml", "FB_ERR_UNSTABLE_GAINS",
         sub(sub(g, kv, "kv = [500.0, 2.0]"), ki, "ki = [10.0, 200.0]")),
        ("torque_limit_beyond_rating.toml", "FB_ERR_LIMIT_EXCEEDS_ACTUATOR",
         sub(g, line_of(g, "torque_limit"), "torque_limit = [1.7, 1.71]")),
        ("valid_float32_torque_limit.toml", "FB_OK",  # 1.7 through float32: within 1 ppm
         sub(g, line_of(g, "torque_limit"), "torque_limit = [1.7000000476837158, 1.7]")),
        ("torque_limit_just_beyond_rating.toml", "FB_ERR_LIMIT_EXCEEDS_ACTUATOR",
         sub(g, line_of(g, "torque_limit"), "torque_limit = [1.7, 1.7000034]")),
        ("velocity_limit_beyond_rating.toml", "FB_ERR_LIMIT_EXCEEDS_ACTUATOR",
         sub(g, line_of(g, "max_velocity"), "max_velocity = [20.0, 9.0]")),
        ("invalid_rate.toml", "FB_ERR_INVALID_VALUE", sub(g, "rate_hz = 1000.0", "rate_hz = 0.0")),
        ("invalid_delay.toml", "FB_ERR_INVALID_VALUE",
         sub(g, "delay_ticks = 0", "delay_ticks = 2")),
        ("invalid_integral_limit.toml", "FB_ERR_INVALID_VALUE",
         sub(g, line_of(g, "integral_limit"), "integral_limit = 0.0")),
        ("invalid_cutoff.toml", "FB_ERR_INVALID_VALUE",
         sub(g, line_of(g, "velocity_cutoff_hz"), "velocity_cutoff_hz = -5.0")),
        ("invalid_efficiency.toml", "FB_ERR_INVALID_VALUE",
         sub(g, line_of(g, "efficiency"), "efficiency = [1.5, 0.5]")),
        ("invalid_mass.toml", "FB_ERR_INVALID_VALUE",
         sub(g, line_of(g, "mass"), "mass = [0.0, 0.196, 0.194, 0.079]")),
        ("invalid_negative_torque_limit.toml", "FB_ERR_INVALID_VALUE",
         sub(g, line_of(g, "torque_limit"), "torque_limit = [-1.0, 1.7]")),
        ("invalid_working_mode.toml", "FB_ERR_INVALID_VALUE",
         sub(g, line_of(g, "working_mode"), "working_mode = [0, 1]")),
        ("invalid_assembly_mode.toml", "FB_ERR_INVALID_VALUE",
         sub(g, line_of(g, "assembly_mode"), "assembly_mode = 3")),
        ("invalid_geometry.toml", "FB_ERR_INVALID_VALUE",
         sub(g, line_of(g, "lengths"), "lengths = [2.0, 0.15, 0.3, 0.3, 0.15]")),
        ("invalid_singularity_margin.toml", "FB_ERR_INVALID_VALUE",
         sub(g, line_of(g, "singularity_margin"), "singularity_margin = 1.5")),
        ("too_large.toml", "FB_ERR_TOO_LARGE",
         sub(g, "[gains]\n", ("#" + "x" * 99 + "\n") * 700 + "[gains]\n")),
        ("plant_valid.toml", "FB_OK", p),
        ("plant_gain_file.toml", "FB_ERR_SCHEMA", g),
        ("plant_unknown_section.toml", "FB_ERR_UNKNOWN_SECTION",
         sub(p, "[model]\n", "[gains]\nkp = [1.0, 1.0]\n\n[model]\n")),
        ("plant_unknown_key.toml", "FB_ERR_UNKNOWN_KEY",
         sub(p, "[model]\n", "[model]\nlink_count = 5\n")),
        ("plant_bad_checksum.toml", "FB_ERR_CHECKSUM",
         sub(p, line_of(p, "payload_mass"), "payload_mass = 0.5", stamp=False)),
        ("plant_nan.toml", "FB_ERR_NONFINITE",
         sub(p, line_of(p, "payload_mass"), "payload_mass = nan")),
        ("plant_invalid_value.toml", "FB_ERR_INVALID_VALUE",
         sub(p, line_of(p, "payload_mass"), "payload_mass = -0.5")),
    ]
    return cases


def generate() -> dict[str, str]:
    g, p = valid_texts()
    files = {os.path.join(DATA, "valid_gains.toml"): g, os.path.join(DATA, "valid_plant.toml"): p}
    manifest = ["# file  expected fb_status (written by make_corpus.py)"]
    for name, code, text in corpus(g, p):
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
