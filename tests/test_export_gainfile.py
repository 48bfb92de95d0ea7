"""The gain file's Python side: write/read round trip, checksum, refusals with the C loader's
codes, the corpus generator, the C header and ROS 2 YAML forms, and `fivebar export`."""

import hashlib
import importlib.util
import json
import os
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
    assert doc["schema"] == "fivebar-gains/1"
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
    header = open(os.path.join(RUNTIME, "include", "fivebar", "fivebar.h")).read()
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


# The Python reader uses tomllib, which reads all of TOML; the C loader reads the subset that
# the writer emits. These corpus files sit in the difference and are refused differently.
PYTHON_READS_DIFFERENTLY = {
    "syntax_hex_number.toml": "FB_OK",           # 0x64 is TOML, not in the runtime's subset
    "syntax_escape_in_string.toml": "FB_OK",     # "\t" escapes likewise
    "duplicate_key.toml": "FB_ERR_SYNTAX",       # tomllib reports duplicates as syntax
    "duplicate_section.toml": "FB_ERR_SYNTAX",
}


def test_python_reader_refuses_the_corpus_with_the_c_codes():
    expected = dict(line.split() for line in open(os.path.join(CORPUS, "EXPECTED"))
                    if line.strip() and not line.startswith("#"))
    assert len(expected) >= 60
    assert all(expected[name] != code for name, code in PYTHON_READS_DIFFERENTLY.items())
    for name, code in expected.items():
        reader = gfm.read_plant_file if name.startswith("plant_") else gfm.read_gain_file
        try:
            reader(os.path.join(CORPUS, name))
            got = "FB_OK"
        except gfm.GainFileError as exc:
            got = exc.code
        assert got == PYTHON_READS_DIFFERENTLY.get(name, code), name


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


@pytest.mark.parametrize("gains_text, needle", [
    ('{"kp": [1.0, 1.0], "kv": [1.0, 1.0]}', "ki"),
    ('{"kp": [1.0, 1.0], "kv": [1.0, 1.0], "ki": [0.0]}', "2 values"),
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
