"""The gain file's Python side: write/read round trip, checksum, refusals with the C loader's
codes, the corpus generator, the C header and ROS 2 YAML forms, and `fivebar export`."""

import hashlib
import importlib.util
import json
import os
import pathlib
import re
import tomllib

import jax.numpy as jnp
import numpy as np
import pytest

from fivebar_jax.cli import main as cli
from fivebar_jax.control.ctc import ControllerConfig, Gains
from fivebar_jax.export import gainfile as gfm
from fivebar_jax.model.params import FiveBarParams
from fivebar_jax.io.params_json import params_to_dict, save_params

RUNTIME = os.path.join(os.path.dirname(gfm.__file__), "runtime")
CORPUS = os.path.join(RUNTIME, "tests", "corpus")


def _params():
    return FiveBarParams.virtual_robot().replace(payload_mass=jnp.array(0.05),
                                                 com_angle=jnp.array([0.01, -0.02, 0.0, 0.03]))


def _gain_file(**config):
    gains = Gains(kp=jnp.array([120.0, 90.5]), kv=jnp.array([30.25, 25.0]),
                  ki=jnp.array([5.0, 0.0]))
    return gfm.make_gain_file(_params(), gains, ControllerConfig(**config),
                              gfm.Limits(max_velocity=(8.0, 9.0), singularity_margin=0.04))


def test_round_trip_is_exact(tmp_path):
    gf = _gain_file(velocity_cutoff_hz=150.0, delay_ticks=1, integral_limit=0.02)
    path = tmp_path / "gains.toml"
    digest = gfm.write_gain_file(path, gf)
    back = gfm.read_gain_file(path)
    assert back.sha256 == digest == gf.sha256
    assert params_to_dict(back.params) == params_to_dict(gf.params)
    assert back.gains.to_dict() == gf.gains.to_dict()
    assert back.config == gf.config and back.limits == gf.limits
    assert back.provenance == gf.provenance
    # plain TOML for any reader, with the checksum over every byte before [checksum]
    text = path.read_text()
    doc = tomllib.loads(text)
    assert doc["schema"] == "fivebar-gains/2"
    assert list(doc)[-1] == "checksum"
    body = text[:text.index("\n[checksum]") + 1]
    assert doc["checksum"]["sha256"] == hashlib.sha256(body.encode()).hexdigest()
    assert doc["gains"]["kv"] == [30.25, 25.0]


def test_provenance_names_sources_version_and_time():
    prov = gfm.make_provenance(b"params bytes", "gains text")
    assert prov["source_params_sha256"] == hashlib.sha256(b"params bytes").hexdigest()
    assert prov["source_gains_sha256"] == hashlib.sha256(b"gains text").hexdigest()
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", prov["created"])
    from fivebar_jax import __version__
    assert prov["package_version"] == __version__


@pytest.mark.parametrize("gains, code", [
    (dict(kp=[0.0, 1.0], kv=[1.0, 1.0], ki=[0.0, 0.0]), "FB_ERR_NONPOSITIVE_GAIN"),
    (dict(kp=[1.0, 1.0], kv=[-1.0, 1.0], ki=[0.0, 0.0]), "FB_ERR_NONPOSITIVE_GAIN"),
    (dict(kp=[1.0, 1.0], kv=[1.0, 1.0], ki=[0.0, -0.1]), "FB_ERR_NONPOSITIVE_GAIN"),
    (dict(kp=[2.0, 1.0], kv=[3.0, 1.0], ki=[6.0, 0.0]), "FB_ERR_UNSTABLE_GAINS"),  # kv kp = ki
    (dict(kp=[float("nan"), 1.0], kv=[1.0, 1.0], ki=[0.0, 0.0]), "FB_ERR_NONFINITE"),
])
def test_writer_refuses_what_the_runtime_refuses(gains, code):
    g = Gains(**{k: jnp.array(v) for k, v in gains.items()})
    with pytest.raises(gfm.GainFileError) as info:
        gfm.make_gain_file(_params(), g)
    assert info.value.code == code


def test_limits_beyond_the_rating_are_refused():
    p = _params()
    over = p.replace(actuators=p.actuators.replace(torque_limit=jnp.array([1.7, 1.8])))
    with pytest.raises(gfm.GainFileError, match="rated 1.7") as info:
        gfm.make_gain_file(over, Gains.paper_hardware())
    assert info.value.code == "FB_ERR_LIMIT_EXCEEDS_ACTUATOR"
    with pytest.raises(gfm.GainFileError) as info:
        gfm.make_gain_file(p, Gains.paper_hardware(), limits=gfm.Limits(max_velocity=(10.0, 1.0)))
    assert info.value.code == "FB_ERR_LIMIT_EXCEEDS_ACTUATOR"
    # 1.7 rounded through float32 (1.70000005) is the rating, not beyond it (1 ppm tolerance)
    f32 = p.replace(actuators=p.actuators.replace(
        torque_limit=jnp.asarray(np.float32([1.7, 1.7]), dtype=jnp.float64)))
    gf = gfm.make_gain_file(f32, Gains.paper_hardware())
    assert float(gf.params.actuators.torque_limit[0]) > 1.7


def test_edited_file_fails_the_checksum(tmp_path):
    path = tmp_path / "g.toml"
    gfm.write_gain_file(path, _gain_file())
    text = path.read_text().replace("kp = [120.0", "kp = [121.0")
    with pytest.raises(gfm.GainFileError) as info:
        gfm.parse_gain_file(text)
    assert info.value.code == "FB_ERR_CHECKSUM"


def test_error_codes_match_the_c_header():
    header = open(os.path.join(RUNTIME, "include", "fivebar", "generated_schema.h")).read()
    pairs = re.findall(r"\bFB_((?:ERR_[A-Z_]*[A-Z]|OK)) = (\d+)", header)
    enum = {f"FB_{name}": int(v) for name, v in pairs}
    assert enum == gfm.ERROR_CODES


def _load_corpus_module():
    spec = importlib.util.spec_from_file_location(
        "make_corpus", os.path.join(RUNTIME, "tests", "make_corpus.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_committed_corpus_is_what_the_generator_writes():
    files = _load_corpus_module().generate()
    assert len(files) > 60
    for path, text in files.items():
        with open(path, "rb") as f:
            assert f.read() == text.encode("latin-1"), f"{path} is stale: run make_corpus.py"


def _expected_corpus():
    return dict(line.split() for line in open(os.path.join(CORPUS, "EXPECTED"))
                if line.strip() and not line.startswith("#"))


def _python_code(path) -> str:
    name = os.path.basename(path)
    reader = (gfm.read_plant_file if name.startswith("plant_") else
              gfm.read_robot_file if name.startswith("robot_") else gfm.read_gain_file)
    try:
        reader(path)
        return "FB_OK"
    except gfm.GainFileError as exc:
        return exc.code


def test_python_reader_refuses_the_corpus_with_the_c_codes():
    """Every corpus file (the grammar's cases and one per key, defect and rule of the spec)
    with the code its manifest states; tests/test_export_runtime.py holds fivebar-rt check to
    the same manifest."""
    expected = _expected_corpus()
    assert len(expected) >= 300
    codes = set(expected.values())
    assert codes == set(gfm.ERROR_CODES) - {"FB_ERR_IO", "FB_ERR_NOT_REGULAR_FILE",
                                            "FB_ERR_WRONG_ROBOT"}, "a code without a case"
    wrong = {name: (code, _python_code(os.path.join(CORPUS, name)))
             for name, code in expected.items()}
    wrong = {k: v for k, v in wrong.items() if v[0] != v[1]}
    assert not wrong


def test_the_generated_files_are_what_the_spec_gives(tmp_path):
    """python -m fivebar_jax.export.codegen into a temporary folder gives the checked-in C
    header and tables, the fuzz dictionary and the corpus byte for byte."""
    from fivebar_jax.export import codegen

    assert codegen.main(["--out", str(tmp_path)]) == 0
    written = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if p.is_file())
    assert len(written) > 300 and "include/fivebar/generated_schema.h" in written
    stale = [rel for rel in written
             if (tmp_path / rel).read_bytes() != open(os.path.join(RUNTIME, rel), "rb").read()]
    assert not stale, f"stale: {stale[:5]} (run python -m fivebar_jax.export.codegen)"
    # and nothing in the corpus folder that the generator does not write
    on_disk = {f"tests/corpus/{n}" for n in os.listdir(CORPUS)}
    assert on_disk <= set(written)


def test_every_rule_of_the_spec_is_implemented_in_c_and_python():
    from fivebar_jax.spec import layout

    c = open(os.path.join(RUNTIME, "src", "gainfile.c")).read()
    for rule in layout.GAIN_RULES:
        assert f"case FB_RULE_{rule.name.upper()}:" in c, rule.name
    assert set(gfm.RULES) == {r.name for r in layout.GAIN_RULES}


def test_no_hand_kept_copy_of_the_codes_or_the_layout():
    """The C sources take codes, names, key tables and structs from the generated header."""
    header = open(os.path.join(RUNTIME, "include", "fivebar", "fivebar.h")).read()
    loader = open(os.path.join(RUNTIME, "src", "gainfile.c")).read()
    for name in ("fb_model", "fb_actuators", "fb_gains", "fb_config", "fb_limits",
                 "fb_gain_file", "fb_status", "fb_fault"):
        assert f"}} {name};" not in header, name
    assert "FB_ERR_IO = " not in header and "FB_RATED_TORQUE_NM 1.7" not in header
    assert '"FB_ERR_IO"' not in loader and '"rate_hz"' not in loader and "kp[" not in "".join(
        ln for ln in loader.splitlines() if "offsetof" in ln)


@pytest.mark.parametrize("kind", ["directory", "fifo"])
def test_reader_refuses_non_regular_files_without_blocking(tmp_path, kind):
    path = tmp_path / "gains.toml"
    if kind == "directory":
        path.mkdir()
    else:
        os.mkfifo(path)
    with pytest.raises(gfm.GainFileError) as info:
        gfm.read_gain_file(path)  # a FIFO without a writer: would block in open() or read()
    assert info.value.code == "FB_ERR_NOT_REGULAR_FILE"


def test_robot_identity_round_trip(tmp_path):
    gf = _gain_file()
    robot = tmp_path / "robot.toml"
    gfm.write_robot_file(robot, gf.params, name="fivebar")
    identity = gfm.read_robot_file(robot)
    gfm.check_robot(gf, identity)
    other = gfm.read_robot_file(robot) | {"name": "other"}
    with pytest.raises(gfm.GainFileError) as info:
        gfm.check_robot(gf, other)
    assert info.value.code == "FB_ERR_WRONG_ROBOT"
    heavier = gf.params.replace(payload_mass=jnp.array(0.3))
    gfm.write_robot_file(robot, heavier, name="fivebar")
    with pytest.raises(gfm.GainFileError, match="model") as info:
        gfm.check_robot(gf, gfm.read_robot_file(robot))
    assert info.value.code == "FB_ERR_WRONG_ROBOT"


def test_c_header_and_ros2_yaml_carry_the_same_values():
    yaml = pytest.importorskip("yaml")
    gf = _gain_file()
    doc = yaml.safe_load(gfm.render_ros2_yaml(gf))["fivebar_ctc_controller"]["ros__parameters"]
    assert doc["gain_file_sha256"] == gf.sha256
    assert doc["gains"]["kp"] == [120.0, 90.5]
    assert doc["actuators"]["armature"] == np.asarray(gf.params.actuators.armature).tolist()
    assert doc["model"]["working_mode"] == [-1, 1]
    header = gfm.render_c_header(gf, "MY_GAINS")
    assert f'#define MY_GAINS_SHA256 "{gf.sha256}"' in header
    assert ".kv = {30.25, 25.0}," in header and ".quantize = 1," in header
    # compiled and compared to the file by tests/test_export_runtime.py


def _write_inputs(tmp_path, gains):
    params = tmp_path / "params.json"
    save_params(_params(), params)
    gpath = tmp_path / "gains.json"
    gpath.write_text(json.dumps(gains))
    return params, gpath


def test_fivebar_export_command(tmp_path, capsys):
    params, gains = _write_inputs(tmp_path, {"kp": [100.0, 100.0], "kv": [500.0, 500.0],
                                             "ki": [10.0, 10.0], "loss": 1e-6})
    out, header, ros = tmp_path / "o" / "g.toml", tmp_path / "o" / "g.h", tmp_path / "o" / "g.yaml"
    rc = cli.main(["export", "--params", str(params), "--gains", str(gains), "--out", str(out),
                   "--header", str(header), "--ros2-yaml", str(ros), "--velocity-cutoff", "200"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "g.toml" in printed and "kp" in printed
    gf = gfm.read_gain_file(out)
    assert gf.gains.to_dict()["kv"] == [500.0, 500.0]
    assert gf.config.velocity_cutoff_hz == 200.0
    assert gf.provenance["source_params_sha256"] == hashlib.sha256(params.read_bytes()).hexdigest()
    assert gf.provenance["source_gains_sha256"] == hashlib.sha256(gains.read_bytes()).hexdigest()
    assert gf.sha256 in header.read_text() and gf.sha256 in ros.read_text()
    summary = json.loads((tmp_path / "o" / "g_summary.json").read_text())
    assert summary["sha256"] == gf.sha256 and summary["stability_margin_kvkp_over_ki"] == [
        5000.0, 5000.0]


def test_fivebar_export_refuses_bad_gains_and_writes_nothing(tmp_path, capsys):
    params, gains = _write_inputs(tmp_path, {"kp": [1.0, 1.0], "kv": [1.0, 1.0],
                                             "ki": [5.0, 0.0]})
    out = tmp_path / "g.toml"
    rc = cli.main(["export", "--params", str(params), "--gains", str(gains), "--out", str(out),
                   "--header", str(tmp_path / "g.h")])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.startswith("fivebar export: error:") and "FB_ERR_UNSTABLE_GAINS" in err
    assert len(err.splitlines()) == 1
    assert sorted(os.listdir(tmp_path)) == ["gains.json", "params.json"]


def test_fivebar_export_refuses_gains_that_did_not_meet_the_tuning_constraints(tmp_path,
                                                                                capsys):
    params, gains = _write_inputs(tmp_path, {"kp": [100.0, 100.0], "kv": [500.0, 500.0],
                                             "ki": [10.0, 10.0], "constraints_met": False})
    out = tmp_path / "o" / "g.toml"
    argv = ["export", "--params", str(params), "--gains", str(gains), "--out", str(out)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fivebar export: error:") and "constraints_met false" in err
    assert len(err.splitlines()) == 1 and not (tmp_path / "o").exists()
    assert cli.main(argv + ["--allow-unmet-constraints"]) == 0  # the user checked them
    assert gfm.read_gain_file(out).gains.to_dict()["kp"] == [100.0, 100.0]


@pytest.mark.parametrize("options, gains_doc, code", [
    (["--rate", "100"], {}, "FB_ERR_RATE_MISMATCH"),  # tuned (by default) for 1 kHz
    (["--no-saturate"], {}, "FB_ERR_SATURATION_OFF"),
    ([], {"kv": [3000.0, 500.0]}, "FB_ERR_SAMPLED_DATA_UNSTABLE"),  # kv dt = 3
    ([], {"controller": {"rate_hz": 100.0}}, "FB_ERR_SAMPLED_DATA_UNSTABLE"),
    (["--singularity-margin", "1e-300"], {}, "FB_ERR_INVALID_VALUE"),
    (["--robot-name", "my robot"], {}, "FB_ERR_INVALID_VALUE"),
])
def test_fivebar_export_refuses_what_the_runtime_refuses(tmp_path, capsys, options, gains_doc,
                                                         code):
    params, gains = _write_inputs(tmp_path, {"kp": [100.0, 100.0], "kv": [500.0, 500.0],
                                             "ki": [10.0, 10.0]} | gains_doc)
    out = tmp_path / "g.toml"
    rc = cli.main(["export", "--params", str(params), "--gains", str(gains), "--out", str(out),
                   *options])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("fivebar export: error:") and f"[{code}]" in err
    assert len(err.splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize("gains_text, needle", [
    ('{"kp": [1.0, 1.0], "kv": [1.0, 1.0]}', "ki"),
    ('{"kp": [1.0, 1.0], "kv": [1.0, 1.0], "ki": [0.0]}', "ki: expected a list of 2 numbers"),
    ("not json", "JSON"),
])
def test_fivebar_export_bad_gains_file(tmp_path, capsys, gains_text, needle):
    params, gains = _write_inputs(tmp_path, {})
    gains.write_text(gains_text)
    rc = cli.main(["export", "--params", str(params), "--gains", str(gains),
                   "--out", str(tmp_path / "g.toml")])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err
    assert not (tmp_path / "g.toml").exists()


@pytest.mark.parametrize("field, value", [("mass", [1e6, 0.196, 0.194, 0.079]),
                                          ("lengths", [0.2, 1e-9, 0.3, 0.3, 0.15]),
                                          ("gravity", [0.0, -1e6])])
def test_validate_params_reads_the_physical_ranges_of_the_spec(field, value):
    from fivebar_jax.model.params import ParamsError, validate_params

    with pytest.raises(ParamsError, match="outside the physical range"):
        validate_params(_params().replace(**{field: jnp.array(value)}))


# ---- the C runtime's comments name Python that exists ----------------------------------------

_C_COMMENT = re.compile(r"/\*.*?\*/|//[^\n]*", re.S)
_DOTTED = re.compile(r"(?<![\w./-])([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)+)(?![\w/(-])")
_PY_PATH = re.compile(r"(?<![\w./-])((?:[A-Za-z_]\w*/)*[A-Za-z_]\w*\.py)\b")
_NOT_PYTHON = {"c", "h", "toml", "json", "csv", "py", "md", "dict", "txt", "yaml", "a", "so"}
_PACKAGE_DIRS = {"fivebar_jax": "fivebar_jax", "fivebar_jax.export": "export",
                 "fivebar_jax.identification": "identification"}


def _c_comment_references():
    """{reference: [files]} of dotted names and .py paths in the comments of export/runtime."""
    out = {}
    for path in sorted(pathlib.Path(RUNTIME).rglob("*")):
        rel = path.relative_to(RUNTIME)
        if path.suffix not in (".c", ".h") or rel.parts[0].startswith("build"):
            continue
        for comment in _C_COMMENT.findall(path.read_text()):
            for ref in _DOTTED.findall(comment) + _PY_PATH.findall(comment):
                if all(len(part) == 1 for part in ref.split(".")):
                    continue  # e.g., i.e.
                if ref.endswith(".py") or ref.rsplit(".", 1)[-1] not in _NOT_PYTHON:
                    out.setdefault(ref, []).append(str(rel))
    return out


def _package_modules():
    """Every module name of the package, from the files (nothing imported)."""
    root = pathlib.Path(RUNTIME).parents[1]
    names = []
    for package, folder in _PACKAGE_DIRS.items():
        for f in (root / folder).rglob("*.py"):
            parts = list(f.relative_to(root / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            if "runtime" in parts or "tests" in parts:
                continue
            names.append(".".join([package, *parts]))
    return sorted(set(names))


def _resolves(ref: str, modules) -> bool:
    import importlib

    from fivebar_jax.spec import layout

    parts = ref.split(".")
    keys = {(s.name, k.name) for lay in layout.LAYOUTS for s in lay.sections for k in s.keys}
    if len(parts) == 2 and tuple(parts) in keys:
        return True  # a gain-file key, section.key
    outside = {"jnp": "jax.numpy", "np": "numpy", "math": "math"}
    candidates = []
    if parts[0] in outside:
        candidates.append((importlib.import_module(outside[parts[0]]), parts[1:]))
    for n in range(len(parts), 0, -1):  # a module path: fivebar_jax.x.y or x.y inside it
        head = ".".join(parts[:n])
        for name in modules:
            if name == head or name.endswith("." + head):
                candidates.append((importlib.import_module(name), parts[n:]))
    for name in modules:  # a class: ControllerConfig.filter_coefficient
        mod = importlib.import_module(name) if f"class {parts[0]}" in _source(name) else None
        if mod is not None:
            candidates.append((mod, parts))
    for obj, rest in candidates:
        try:
            for attr in rest:
                obj = getattr(obj, attr)
            return True
        except AttributeError:
            continue
    return False


def _source(module: str) -> str:
    import importlib.util

    spec = importlib.util.find_spec(module)
    return open(spec.origin).read() if spec and spec.origin else ""


def test_c_comments_name_python_that_exists():
    """Issue 20: the C runtime cited closed_form.rotate and closed_form.add, which no longer
    exist. Every dotted name in its comments is a gain-file key (section.key) or resolves to an
    object of fivebar_jax (module.function, Class.attribute, numpy/jax.numpy/math), and every
    .py path names a file of the package."""
    refs = _c_comment_references()
    modules = _package_modules()
    assert len(refs) > 30 and "closed_form.solve2" in refs
    root = pathlib.Path(RUNTIME).parents[1]
    files = [str(p.relative_to(root)) for p in root.rglob("*.py")]
    broken = {}
    for ref, where in refs.items():
        if ref.endswith(".py"):
            ok = any(f == ref or f.endswith("/" + ref) for f in files)
        else:
            ok = _resolves(ref, modules)
        if not ok:
            broken[ref] = sorted(set(where))
    assert not broken, f"comments naming Python that does not exist: {broken}"


def test_the_cross_reference_check_catches_a_stale_name():
    modules = _package_modules()
    assert not _resolves("closed_form.rotate", modules)
    assert not _resolves("control.no_such_function", modules)
    assert _resolves("closed_form.solve2", modules) and _resolves("limits.stop_mode", modules)
    assert _resolves("ControllerConfig.filter_coefficient", modules)


# ---- the drive in the gain file (issues 18 and 19) -------------------------------------------

def _with_drive(latency=0.0, current_time_constant=(0.0, 0.0), **drive):
    from fivebar_jax.model.drive import DriveParams

    return _params().replace(drive=DriveParams(latency=np.asarray(latency),
                                               current_time_constant=np.asarray(
                                                   current_time_constant), **drive))


def test_drive_round_trip_and_the_ideal_drive_writes_no_section(tmp_path):
    gains = Gains(kp=jnp.array([100.0, 100.0]), kv=jnp.array([500.0, 500.0]),
                  ki=jnp.array([10.0, 10.0]))
    ideal = gfm.render_gain_file(gfm.make_gain_file(_params(), gains, provenance={}))
    assert "[drive]" not in ideal
    params = _with_drive(2e-4, (5e-4, 3e-4))
    gf = gfm.make_gain_file(params, gains, provenance={})
    text = gfm.render_gain_file(gf)
    assert tomllib.loads(text)["drive"] == {"latency": 2e-4, "current_time_constant": [5e-4, 3e-4]}
    # the drive is the only difference from the ideal robot's file (the model hash leaves it out)
    strip = lambda t: t[:t.index("\n[checksum]")].split("\n# What the drive")[0].rstrip()  # noqa
    assert strip(text) == strip(ideal)
    back = gfm.parse_gain_file(text)
    assert float(back.params.drive.latency) == 2e-4
    assert np.asarray(back.params.drive.current_time_constant).tolist() == [5e-4, 3e-4]
    assert gfm.render_gain_file(back) == text
    # an explicit [drive] at the defaults reads as the ideal drive; absent keys too
    sections = gfm.gain_file_sections(gf)
    sections["drive"] = {"latency": 0.0}
    back = gfm.parse_gain_file(gfm.render_sections(gfm.SCHEMA, sections))
    assert np.asarray(back.params.drive.current_time_constant).tolist() == [0.0, 0.0]
    assert gfm.render_gain_file(back) == ideal


def test_latency_that_destabilises_the_gains_is_refused_by_the_writer():
    """kv = 1000 at 1 kHz: stable without latency, unstable with 0.9 of a tick of it."""
    gains = Gains(kp=jnp.array([100.0, 100.0]), kv=jnp.array([1000.0, 500.0]),
                  ki=jnp.array([10.0, 10.0]))
    gfm.make_gain_file(_params(), gains)
    gfm.make_gain_file(_with_drive(0.5e-3), gains)
    with pytest.raises(gfm.GainFileError) as info:
        gfm.make_gain_file(_with_drive(0.9e-3), gains)
    assert info.value.code == "FB_ERR_SAMPLED_DATA_UNSTABLE" and "joint 2" in str(info.value)
    with pytest.raises(gfm.GainFileError) as info:
        gfm.make_gain_file(_with_drive(1.5e-3), gains)  # more than a period
    assert info.value.code == "FB_ERR_INVALID_VALUE"


def test_fivebar_export_refuses_gains_the_drive_destabilises(tmp_path, capsys):
    params = tmp_path / "params.json"
    save_params(_with_drive(0.9e-3), params)
    gains = tmp_path / "gains.json"
    gains.write_text(json.dumps({"kp": [100.0, 100.0], "kv": [1000.0, 500.0], "ki": [10.0, 10.0]}))
    out = tmp_path / "g.toml"
    rc = cli.main(["export", "--params", str(params), "--gains", str(gains), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "[FB_ERR_SAMPLED_DATA_UNSTABLE]" in err and not out.exists()
    save_params(_with_drive(0.2e-3, (5e-4, 5e-4)), params)
    assert cli.main(["export", "--params", str(params), "--gains", str(gains),
                     "--out", str(out)]) == 0
    assert gfm.read_gain_file(out).params.drive.current_time_constant.tolist() == [5e-4, 5e-4]


def test_drive_rule_agrees_with_the_margins_loop_built_by_discrete_plant():
    """The validator's polynomial (stability.drive_characteristic_polynomial, modified
    z-transform, in w = z - 1) against the eigenvalues of margins.joint_loop, whose plant
    margins.discrete_plant builds from matrix exponentials: the same spectral radius on random
    gains, rates, filters, delays, latencies and current loops; the same decision off the
    boundary."""
    import math

    from fivebar_jax.control import margins as mg
    from fivebar_jax.control import stability as st

    rng = np.random.default_rng(18)
    worst, decided = 0.0, 0
    for _ in range(300):
        cfg = ControllerConfig(rate_hz=float(rng.choice([250.0, 1000.0, 4000.0])),
                               velocity_cutoff_hz=None if rng.random() < 0.5
                               else 10 ** rng.uniform(1, 3), delay_ticks=int(rng.integers(0, 2)))
        kv, kp = 10 ** rng.uniform(0, 3.3), 10 ** rng.uniform(0, 5.5)
        ki = 0.0 if rng.random() < 0.2 else kv * kp * 10 ** rng.uniform(-3, -0.1)
        f = float(rng.choice([0.0, 1.0, rng.uniform()]))
        tc = float(rng.choice([0.0, 10 ** rng.uniform(-5, -2)]))
        jd = mg.JointDrive(j_motor=0.0, j_link=1.0, m_hat=1.0, current_time_constant=tc,
                           latency=f * cfg.dt)
        poles = np.linalg.eigvals(mg.joint_loop(kp, kv, ki, jd, cfg))
        if ki == 0:  # margins keeps the unused integral's pole at z = 1
            poles = np.delete(poles, np.argmin(np.abs(poles - 1.0)))
        rho = np.max(np.abs(poles))
        margin = st.drive_decay_margin(kp, kv, ki, cfg.dt, cfg.filter_coefficient,
                                       cfg.delay_ticks, f, tc, 0.0)
        worst = max(worst, abs(math.sqrt(1.0 + margin) - rho))
        bound = st.max_spectral_radius(cfg)
        if abs(rho / bound - 1.0) > 1e-9 and f + tc > 0:
            g = Gains(kp=np.full(2, kp), kv=np.full(2, kv), ki=np.full(2, ki))
            ok = st.joints_stable_with_drive(g, cfg, f * cfg.dt, tc)[0]
            assert ok == (rho <= bound and st.continuous_stable(g))
            decided += 1
    assert worst < 1e-10 and decided > 150
