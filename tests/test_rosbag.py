"""ROS 2 bags (fivebar_jax.io.rosbag, `fivebar convert`, `fivebar identify BAG`): bags are
written here with the same library (rosbags; no ROS install), MCAP and sqlite3 storage.

- a bag of a simulated run (joint_states: theta5 in degrees, efforts as motor current in mA
  and torque in N m, receive times jittered) identifies to the same parameters as the CSV of
  the same run: 1e-6 relative, each, for the base and standard parameters of LS, WLS and the
  LMI and for the params written (the readable nearest-to-prior ones);
- header stamps with jitter and a gap: two segments, values on the uniform grid within the
  interpolation and quantisation error of the analytic signal, a known 3 ms command-to-
  response delay recovered;
- bad mappings and bags: one line, exit 2, nothing written.
"""

import json
import os

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from fivebar_jax.cli import main as cli
from fivebar_jax.model.params import FiveBarParams

TS = get_typestore(Stores.ROS2_HUMBLE)
JointState = TS.types["sensor_msgs/msg/JointState"]
Header = TS.types["std_msgs/msg/Header"]
Time = TS.types["builtin_interfaces/msg/Time"]
STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
T0_NS = 1_700_000_000_000_000_000
PAPER = FiveBarParams.paper()


def _read(path):
    """A log CSV (``#`` comments, a header row) -> dict name -> (T,) array."""
    lines = [ln for ln in open(path).read().splitlines() if ln and not ln.startswith("#")]
    data = np.loadtxt(lines[1:], delimiter=",", ndmin=2)
    return {name: data[:, i] for i, name in enumerate(lines[0].split(","))}


def _joint_state(stamp_ns, position, effort=(), velocity=()):
    return JointState(header=Header(stamp=Time(sec=int(stamp_ns // 10**9),
                                               nanosec=int(stamp_ns % 10**9)), frame_id=""),
                      name=["joint2", "joint5"], position=np.asarray(position, dtype=float),
                      velocity=np.asarray(velocity, dtype=float),
                      effort=np.asarray(effort, dtype=float))


def _write_bag(path, storage, topics):
    """topics: name -> list of (receive time ns, message)."""
    with Writer(path, version=9, storage_plugin=STORAGES[storage]) as w:
        conns = {name: w.add_connection(name, JointState.__msgtype__, typestore=TS)
                 for name in topics}
        rows = sorted((ns, name, msg) for name, msgs in topics.items() for ns, msg in msgs)
        for ns, name, msg in rows:
            w.write(conns[name], ns, TS.serialize_cdr(msg, JointState.__msgtype__))
    return path


def _standing_bag(path, storage, n):
    """A bag of ``n`` joint states 1 ms apart of the robot standing at (0.8, 2.3) rad."""
    msgs = [(T0_NS + k * 10**6, _joint_state(T0_NS + k * 10**6, [0.8, 2.3], [0.0, 0.0]))
            for k in range(n)]
    return _write_bag(path, storage, {"/joint_states": msgs})


MAPPING = """\
stamp: header
columns:
  theta2: {topic: /joint_states, field: position, joint: joint2, unit: rad}
  theta5: {topic: /joint_states, field: position, joint: joint5, unit: deg}
  tau2:   {topic: /joint_states, field: effort, joint: joint2, unit: N m}
  tau5:   {topic: /joint_states, field: effort, index: 1, unit: mA}
"""


@pytest.fixture(scope="module")
def run_logs(tmp_path_factory):
    from fivebar_jax.identification import generate as gen

    d = tmp_path_factory.mktemp("logs")
    return gen.generate_logs(d, n_runs=2, duration=8.0, seed=3)


def _bag_of_log(path, csv, storage, rng):
    data = _read(csv)
    a = PAPER.actuators
    k5 = float(a.torque_constant[1] * a.gear_ratio[1] * a.efficiency[1])
    msgs = []
    rows = [dict(zip(data, r)) for r in zip(*data.values())]
    for row in rows:
        stamp = T0_NS + int(round(row["t"] * 1e9))
        msg = _joint_state(stamp, [row["theta2"], np.degrees(row["theta5"])],
                           [row["tau2"], 1e3 * row["tau5"] / k5])
        msgs.append((stamp + int(rng.uniform(0, 0.8e6)), msg))  # receive-time jitter
    return _write_bag(path, storage, {"/joint_states": msgs})


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_bag_identifies_like_the_csv_of_the_same_run(tmp_path, run_logs, storage):
    rng = np.random.default_rng(0)
    bags = [_bag_of_log(tmp_path / f"bag{k}", csv, storage, rng)
            for k, csv in enumerate(run_logs)]
    mapping = tmp_path / "map.yaml"
    mapping.write_text(MAPPING)
    from_csv, from_bag = tmp_path / "csv" / "params.json", tmp_path / "bag" / "params.json"
    assert cli.main(["identify", *run_logs, "--out", str(from_csv)]) == 0
    assert cli.main(["identify", *map(str, bags), "--mapping", str(mapping),
                     "--out", str(from_bag)]) == 0
    a, b = (json.loads(p.with_name("params.report.json").read_text())
            for p in (from_csv, from_bag))
    # the closed-form estimators (LS, WLS): base and standard parameters to 1e-6, each
    for m in ("ls", "wls"):
        np.testing.assert_allclose([r[m] for r in b["base_parameters"]],
                                   [r[m] for r in a["base_parameters"]], rtol=1e-6)
        np.testing.assert_allclose(list(b["standard_parameters"][m].values()),
                                   list(a["standard_parameters"][m].values()), rtol=1e-6)
    # the LMI and the readable parameters (conic solves, polished to their exact KKT points):
    # base and standard parameters, the params written, to 1e-6 each too
    np.testing.assert_allclose([r["lmi"] for r in b["base_parameters"]],
                               [r["lmi"] for r in a["base_parameters"]], rtol=1e-6)
    np.testing.assert_allclose(list(b["standard_parameters"]["lmi"].values()),
                               list(a["standard_parameters"]["lmi"].values()), rtol=1e-6)
    pa, pb = (json.loads(p.read_text()) for p in (from_csv, from_bag))
    for x, y in [(pa[k], pb[k]) for k in ("mass", "inertia", "com_distance")] + [
            (pa["actuators"][k], pb["actuators"][k]) for k in ("armature", "viscous",
                                                              "coulomb")]:
        np.testing.assert_allclose(y, x, rtol=1e-6)
    # the converted logs are the CSV's columns, to rounding of the unit conversions
    conv = _read(tmp_path / "bag" / "params_logs" / "bag0.csv")
    orig = _read(run_logs[0])
    for col in ("t", "theta2", "theta5", "tau2", "tau5"):
        np.testing.assert_allclose(conv[col], orig[col], rtol=1e-12, atol=1e-15)
    report = json.loads((tmp_path / "bag" / "params.report.json").read_text())
    assert [len(r["segments"]) for r in report["bags"]] == [1, 1]


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_jitter_gap_and_delay(tmp_path, storage):
    rng = np.random.default_rng(1)
    counts = float(PAPER.actuators.encoder_counts[1])
    step = 1e-3
    t = np.arange(6000) * step + rng.uniform(-0.3e-3, 0.3e-3, 6000)  # header-stamp jitter
    t = t[(t < 3.0) | (t > 3.05)]  # a 50 ms gap

    def theta(t):
        return np.column_stack([0.8 + 0.2 * np.sin(2 * np.pi * 0.5 * t),
                                2.3 + 0.15 * np.cos(2 * np.pi * 0.7 * t)])

    def command(t):
        return 0.3 * np.sin(2 * np.pi * 3.1 * t) + 0.2 * np.sin(2 * np.pi * 7.3 * t + 1.0)

    delay = 3e-3
    th = theta(t)
    states, commands = [], []
    for k, tk in enumerate(t):
        ns = T0_NS + int(round(tk * 1e9))
        pos = [th[k, 0], np.round(th[k, 1] / (2 * np.pi) * counts)]  # theta5 in counts
        states.append((ns + 200_000, _joint_state(ns, pos, [command(tk - delay), 0.1])))
        commands.append((ns + 100_000, _joint_state(ns, [0, 0], [command(tk), 0.1])))
    bag = _write_bag(tmp_path / "bag", storage, {"/joint_states": states,
                                                 "/joint_commands": commands})
    mapping = tmp_path / "map.yaml"
    mapping.write_text(MAPPING.replace("unit: deg}", "unit: counts}").replace("mA", "N m")
                       + "delay:\n"
                       "  command: {topic: /joint_commands, field: effort, joint: joint2}\n"
                       "  response: {topic: /joint_states, field: effort, joint: joint2}\n")
    out = tmp_path / "out" / "log.csv"
    assert cli.main(["convert", str(bag), "--mapping", str(mapping), "--out", str(out)]) == 0
    segs = [tmp_path / "out" / "log_seg1.csv", tmp_path / "out" / "log_seg2.csv"]
    assert all(p.exists() for p in segs) and not out.exists()
    meta = json.loads(segs[1].with_suffix(".json").read_text())
    report = meta["conversion"]
    assert {g["topic"] for g in report["gaps"]} == {"/joint_states", "/joint_commands"}
    assert all(2.99 < g["start_s"] < 3.0 and 3.05 < g["end_s"] < 3.06 for g in report["gaps"])
    assert meta["rate_hz"] == 1000.0
    assert abs(report["delay"]["delay_s"] - delay) < 1e-4
    assert 0.1e-3 < report["stamp_jitter_s"]["max_abs"] <= 0.6e-3
    q = 2 * np.pi / counts
    for p in segs:
        d = _read(p)
        start = json.loads(p.with_suffix(".json").read_text())["start_stamp_s"] - T0_NS * 1e-9
        true = theta(d["t"] + start)
        # linear interpolation: |error| <= h^2 / 8 max|f''| with h up to 1.6 ms; + 1 count
        bound = (1.6e-3) ** 2 / 8 * 0.2 * (2 * np.pi * 0.5) ** 2
        assert np.max(np.abs(d["theta2"] - true[:, 0])) < bound + 1e-12
        assert np.max(np.abs(d["theta5"] - true[:, 1])) < bound + q
        assert 2.9 < d["t"][-1] < 3.0
    # the segments feed identify's reader (uniform time, sidecar rate) unchanged
    from fivebar_jax.identification.logio import read_log

    log = read_log(segs[0], PAPER)
    assert log.n > 2900 and not any("resampled" in n for n in log.notes)


@pytest.mark.parametrize("text, message", [
    ("columns: {theta2: {topic: /joint_states, field: position, joint: joint2}}",
     "columns ['theta5', 'tau2', 'tau5'] missing"),
    (MAPPING.replace("unit: deg", "unit: grad"), "unit 'grad' is not one of"),
    (MAPPING.replace("/joint_states, field: effort, index: 1", "/effort, field: data"),
     "topic '/effort' (for tau5) is not in the bag"),
    (MAPPING.replace("joint: joint2, unit: N m", "joint: elbow, unit: N m"),
     "joint 'elbow' not in the message's names"),
    ("columns: [1, 2", "malformed YAML"),
])
def test_bad_mappings_one_line_nothing_written(tmp_path, capsys, text, message):
    bag = _standing_bag(tmp_path / "bag", "mcap", 400)
    mapping = tmp_path / "map.yaml"
    mapping.write_text(text)
    out = tmp_path / "out"
    code = cli.main(["identify", str(bag), "--mapping", str(mapping),
                     "--out", str(out / "params.json")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("fivebar identify: error: ") and "\n" not in err
    assert message in err, err
    assert not out.exists()


def test_convert_to_a_name_without_extension_can_be_run_again(tmp_path, capsys):
    """--out NAME writes NAME.csv; a second run with --force replaces it (its outputs list the
    file it writes), and leaves a user's NAME_seg_notes.csv alone."""
    bag = _standing_bag(tmp_path / "bag", "mcap", 400)
    mapping = tmp_path / "map.yaml"
    mapping.write_text(MAPPING)
    out = tmp_path / "run"
    notes = tmp_path / "run_seg_notes.csv"
    notes.write_text("mine")
    argv = ["convert", str(bag), "--mapping", str(mapping), "--out", str(out)]
    assert cli.main(argv) == 0
    first = (tmp_path / "run.csv").read_bytes()
    assert cli.main(argv + ["--force"]) == 0, capsys.readouterr().err
    assert (tmp_path / "run.csv").read_bytes() == first and notes.read_text() == "mine"
    assert not [n for n in os.listdir(tmp_path) if ".tmp-" in n or ".old-" in n]


def test_mapping_scale_written_as_yaml_writes_it(tmp_path):
    """``scale: 1e-3`` (YAML 1.1 reads it as a string: no dot) is the number 0.001, as in
    YAML 1.2; a quoted number or a word stays a string and is refused."""
    from fivebar_jax.io.rosbag import BagError, read_mapping

    mapping = tmp_path / "map.yaml"
    mapping.write_text(MAPPING.replace("unit: mA}", "unit: A, scale: 1e-3, offset: -2E-1}"))
    src = read_mapping(mapping).columns["tau5"]
    assert src.scale == 0.001 and src.offset == -0.2
    for bad in ("'1e-3'", "milli"):
        mapping.write_text(MAPPING.replace("unit: mA}", f"unit: A, scale: {bad}}}"))
        with pytest.raises(BagError, match=r"tau5.scale: expected a number"):
            read_mapping(mapping)


def test_bag_without_mapping_is_refused(tmp_path, capsys):
    bag = _standing_bag(tmp_path / "bag", "sqlite3", 10)
    assert cli.main(["identify", str(bag), "--out", str(tmp_path / "p.json")]) == 2
    assert "a bag needs --mapping" in capsys.readouterr().err


def test_runtime_log_goes_straight_back_into_identify(tmp_path):
    """fivebar-rt's own log (run.csv + its run.json statistics as sidecar) is an identify
    input as it is: an 8 s excitation played by the C runtime on its simulated robot (the gain
    file's model: friction 0.020/0.024 N m s/rad, 0.040/0.035 N m) gives that friction back."""
    from fivebar_jax.control import trajectories as tr
    from fivebar_jax.export import gainfile as gfm
    from fivebar_jax.export import runner
    from fivebar_jax.identification import generate as gen
    from fivebar_jax.io.params_json import save_params

    valid = runner.runtime_source_dir() / "tests" / "data" / "valid_gains.toml"
    gf = gfm.read_gain_file(valid)
    traj, _ = gen.random_excitation(gf.params, tr.ticks(8.0, gf.config.rate_hz),
                                    np.random.default_rng(0))
    res = runner.run_simulated(valid, 8.0, tmp_path / "rt", out_dir=tmp_path / "run",
                               reference=traj.reference, fast=True, realtime=False)
    assert res["fault"] == "none"
    save_params(gf.params, tmp_path / "prior.json")
    out = tmp_path / "id" / "params.json"
    assert cli.main(["identify", res["log"], "--prior", str(tmp_path / "prior.json"),
                     "--out", str(out)]) == 0
    got = json.loads(out.read_text())["actuators"]
    for key in ("viscous", "coulomb"):
        np.testing.assert_allclose(got[key], np.asarray(getattr(gf.params.actuators, key)),
                                   rtol=0.01)
