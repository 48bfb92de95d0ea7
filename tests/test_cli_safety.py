"""The command line refuses what would be unsafe, in one line (``fivebar CMD: error: ...``,
exit 2), and writes nothing half: strict JSON types in every reader (no truthy strings, no
booleans as numbers, working_mode exactly +-1), folders and FIFOs as inputs refused without
blocking, outputs that exist refused unless --force (and replaced as a whole with it), a
failed or interrupted run leaves the old outputs as they were, Ctrl-C exits 130 with one
line, and the log reader's memory does not grow with the text of the file."""

import contextlib
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from fivebar_jax.cli import main as cli
from fivebar_jax.io import files
from fivebar_jax.io.outputs import OutputExistsError, OutputTransaction


@pytest.fixture
def alarm():
    """Fail (instead of hanging) when a call blocks, e.g. on opening a FIFO."""
    def on_alarm(signum, frame):
        raise TimeoutError("blocked")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(120)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


def _one_line_error(capsys, cmd):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith(f"fivebar {cmd}: error: "), err
    return err


def _write(path, doc):
    path.write_text(json.dumps(doc))
    return str(path)


# --- strict JSON types -------------------------------------------------------------------

@pytest.mark.parametrize("change, needle", [
    ({"working_mode": 5}, "params.working_mode: expected a list of 2 signs (1 or -1), got 5"),
    ({"working_mode": [-1.7, 1.2]}, "params.working_mode: expected a list of 2 signs (1 or -1), "
                                    "got [-1.7, 1.2]"),
    ({"working_mode": [True, -1]}, "params.working_mode: expected a list of 2 signs"),
    ({"assembly_mode": True}, "params.assembly_mode: expected 1 or -1, got true"),
    ({"payload_mass": "0.1"}, 'params.payload_mass: expected a number or a list of numbers, '
                              'got "0.1"'),
    ({"gravity": [0.0, True]}, "params.gravity: expected a list of numbers, got [0.0, true]"),
])
@pytest.mark.parametrize("argv", [
    ["params", "--template", "{out}", "--from", "{p}"],
    ["export", "--gains", "{g}", "--params", "{p}", "--out", "{out}"],
    ["tune", "--params", "{p}", "--out", "{out}"],
    ["simulate", "--plant-params", "{p}", "--out", "{out}"],
    ["montecarlo", "--params", "{p}", "--gains", "{g}", "--n", "8", "--out", "{out}"],
    ["export-mjcf", "--params", "{p}", "--out", "{out}"],
])
def test_bad_params_types_are_one_line_in_every_command(tmp_path, capsys, params_doc, gains_doc,
                                                        change, needle, argv):
    p = _write(tmp_path / "p.json", params_doc | change)
    g = _write(tmp_path / "g.json", gains_doc)
    out = tmp_path / "out" / "o.json"
    argv = [a.format(p=p, g=g, out=out) for a in argv]
    assert cli.main(argv) == 2
    assert needle in _one_line_error(capsys, argv[0])
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("controller, needle", [
    ({"saturate": "false"}, 'controller.saturate: expected true or false, got "false"'),
    ({"quantize": "no"}, 'controller.quantize: expected true or false, got "no"'),
    ({"quantize": 1}, "controller.quantize: expected true or false, got 1"),
    ({"rate_hz": True}, "controller.rate_hz: expected a number, got true"),
    ({"delay_ticks": True}, "controller.delay_ticks: expected an integer, got true"),
    ({"delay_ticks": 0.5}, "controller.delay_ticks: expected an integer, got 0.5"),
    ({"velocity_cutoff_hz": "200"}, 'controller.velocity_cutoff_hz: expected a number or null'),
    ({"integral_limit": [0.05]}, "controller.integral_limit: expected a number"),
])
def test_gains_controller_section_types_are_strict(tmp_path, capsys, params_doc, gains_doc,
                                                   controller, needle):
    p = _write(tmp_path / "p.json", params_doc)
    g = _write(tmp_path / "g.json", gains_doc | {"controller": gains_doc["controller"]
                                                 | controller})
    out = tmp_path / "gains.toml"
    assert cli.main(["export", "--gains", g, "--params", p, "--out", str(out)]) == 2
    assert needle in _one_line_error(capsys, "export")
    assert not out.exists()


def test_controller_types_cover_every_setting():
    import dataclasses

    from fivebar_jax.control.ctc import ControllerConfig
    from fivebar_jax.io.gains_json import CONTROLLER_TYPES

    assert set(CONTROLLER_TYPES) == {f.name for f in dataclasses.fields(ControllerConfig)}


@pytest.mark.parametrize("kp, needle", [
    ([True, 100.0], "kp: expected a list of 2 numbers, got [true, 100.0]"),
    (["100", "100"], 'kp: expected a list of 2 numbers, got ["100", "100"]'),
    ([100.0, float("nan")], "kp: expected a list of 2 numbers, got [100.0, NaN]"),
    (100.0, "kp: expected a list of 2 numbers, got 100.0"),
])
def test_gains_values_types_are_strict(tmp_path, gains_doc, kp, needle):
    from fivebar_jax.io.gains_json import read_gains_json

    g = _write(tmp_path / "g.json", gains_doc | {"kp": kp})
    with pytest.raises(ValueError) as info:
        read_gains_json(g)
    assert needle in str(info.value)


@pytest.mark.parametrize("doc, needle", [
    ({"mass": True}, "uncertainty.mass: expected a number, got true"),
    ({"payload_mass": [0.0, "0.1"]}, "uncertainty.payload_mass: expected a list of 2 numbers"),
    ({"latency": [0.0]}, "uncertainty.latency: expected a list of 2 numbers, got [0.0]"),
    ({"delay_probability": "0.1"}, "uncertainty.delay_probability: expected a number"),
    ([0.1], "uncertainty: expected a JSON object"),
])
def test_uncertainty_types_are_strict(tmp_path, doc, needle):
    from fivebar_jax.io.uncertainty_json import read_uncertainty

    with pytest.raises(ValueError) as info:
        read_uncertainty(_write(tmp_path / "u.json", doc))
    assert needle in str(info.value)
    assert read_uncertainty(_write(tmp_path / "ok.json", {"mass": 0.1, "latency": None})).mass \
        == 0.1


def test_uncertainty_reads_back_what_a_study_records(tmp_path):
    """null kinematic tolerances (exact), as ``Uncertainty.to_dict`` writes them and
    docs/formats.md allows, are read back; an integer past float's range is refused in one
    line, not with an OverflowError."""
    from fivebar_jax.io.uncertainty_json import read_uncertainty
    from fivebar_jax.studies.montecarlo import Uncertainty

    recorded = Uncertainty().to_dict()
    assert all(recorded[k] is None for k in Uncertainty._KINEMATIC)
    assert read_uncertainty(_write(tmp_path / "u.json", recorded)) == Uncertainty()
    with pytest.raises(ValueError, match="uncertainty.mass: expected a number"):
        read_uncertainty(_write(tmp_path / "big.json", {"mass": 10 ** 400}))


def test_log_sidecar_types_are_strict(tmp_path):
    from fivebar_jax.identification.logio import validate_log
    from fivebar_jax.io.log_csv import write_log
    from fivebar_jax.model.params import FiveBarParams

    import numpy as np

    t = np.arange(300) / 1000.0
    cols = {"t": t, "theta2": 0.57 + 0.1 * np.sin(t), "theta5": 2.56 + 0.1 * np.cos(t),
            "tau2": 0.1 * np.sin(t), "tau5": 0.1 * np.cos(t)}
    write_log(tmp_path / "log.csv", cols, {"rate_hz": True})
    log, problems = validate_log(tmp_path / "log.csv", FiveBarParams.paper())
    assert log is None and problems == [f"{tmp_path / 'log.json'}: rate_hz: expected a number, "
                                        "got true"]
    for meta, needle in (({"controller": {"saturate": "false"}},
                          'controller.saturate: expected true or false, got "false"'),
                         ({"gains": {"kp": [True, 1.0]}}, "gains.kp: expected a list of 2")):
        write_log(tmp_path / "log.csv", cols, meta)
        log, problems = validate_log(tmp_path / "log.csv", FiveBarParams.paper())
        assert log is None and needle in problems[0]
    write_log(tmp_path / "log.csv", cols, {"rate_hz": 1000.0, "controller": {"saturate": True}})
    assert validate_log(tmp_path / "log.csv", FiveBarParams.paper())[1] == []


# --- non-regular input files -------------------------------------------------------------

@pytest.mark.parametrize("kind", ["folder", "fifo"])
@pytest.mark.parametrize("argv", [
    ["tune", "--params", "{x}", "--out", "{out}"],
    ["tune", "--params", "virtual", "--init", "{x}", "--out", "{out}"],
    ["tune", "--params", "virtual", "--uncertainty", "{x}", "--out", "{out}"],
    ["export", "--gains", "{x}", "--out", "{out}"],
    ["simulate", "--trajectory", "{x}", "--out", "{out}"],
    ["identify", "{x}", "--out", "{out}"],
    ["identify", "--prior", "{x}", "{x}", "--out", "{out}"],
    ["excitation", "--params", "{x}", "--out", "{out}"],
    ["montecarlo", "--params", "virtual", "--gains", "g.json", "--n", "4",
     "--from-identification", "{x}", "--out", "{out}"],
])
def test_folders_and_fifos_as_inputs_are_refused_without_blocking(tmp_path, capsys, alarm,
                                                                 kind, argv):
    x = tmp_path / "input"
    if kind == "folder":
        x.mkdir()
    else:
        os.mkfifo(x)
    out = tmp_path / "out" / "o.json"
    argv = [a.format(x=x, out=out) for a in argv]
    assert cli.main(argv) == 2
    err = _one_line_error(capsys, argv[0])
    assert f"{x}: is a {'folder' if kind == 'folder' else 'FIFO'}, not a regular file" in err
    assert not (tmp_path / "out").exists()


def test_read_input_bytes_refuses_devices_and_missing_files(tmp_path):
    with pytest.raises(ValueError, match="/dev/null: is a device, not a regular file"):
        files.read_input_bytes("/dev/null")
    with pytest.raises(ValueError, match="no such file"):
        files.read_input_bytes(tmp_path / "missing")


# --- outputs: refused unless --force, all or nothing -------------------------------------

def test_a_bad_option_is_one_line_too(capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["montecarlo", "--params", "virtual", "--gains", "g.json"])
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err == "fivebar montecarlo: error: the following arguments are required: --n"


def test_every_command_lists_its_outputs_and_documents_force():
    import argparse

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, p in sub.choices.items():
        force = [a for a in p._actions if "--force" in a.option_strings]
        assert force and "replace outputs that exist" in force[0].help, name


def test_every_drive_option_offers_the_studies_drive_modes():
    import argparse

    from fivebar_jax.studies.montecarlo import DRIVE_MODES

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    drives = {name: a for name, p in sub.choices.items() for a in p._actions
              if "--drive" in a.option_strings}
    assert set(drives) == {"tune", "sweep", "montecarlo"}
    for name, a in drives.items():
        assert tuple(a.choices) == DRIVE_MODES and a.default == "auto", name


def test_an_existing_output_is_refused_unless_force(tmp_path, capsys):
    out = tmp_path / "p.json"
    out.write_text("my robot's params\n")
    assert cli.main(["params", "--template", str(out)]) == 2
    err = _one_line_error(capsys, "params")
    assert "p.json exists (file); give --force to replace it" in err
    assert out.read_text() == "my robot's params\n"
    assert cli.main(["params", "--template", str(out), "--force"]) == 0
    assert json.loads(out.read_text())["schema"] == "fivebar-params/1"
    assert sorted(os.listdir(tmp_path)) == ["p.json"]  # nothing moved aside is left


def test_export_refuses_to_replace_a_gain_file(tmp_path, capsys, params_doc, gains_doc):
    p = _write(tmp_path / "p.json", params_doc)
    g = _write(tmp_path / "g.json", gains_doc)
    out = tmp_path / "robot" / "gains.toml"
    out.parent.mkdir()
    out.write_text("the robot's gain file\n")
    assert cli.main(["export", "--gains", g, "--params", p, "--out", str(out)]) == 2
    assert "gains.toml exists (file); give --force" in _one_line_error(capsys, "export")
    assert out.read_text() == "the robot's gain file\n"
    assert os.listdir(out.parent) == ["gains.toml"]


def test_force_replaces_a_folder_as_a_whole(tmp_path):
    out = tmp_path / "mc"
    out.mkdir()
    (out / "envelope.png").write_text("from an earlier run")
    (out / "summary.json").write_text("old")
    with OutputTransaction([out], force=True) as tx:
        staged = tx.staged(out)
        assert os.path.dirname(os.path.dirname(staged)) == str(tmp_path) and staged != str(out)
        os.makedirs(staged)
        with open(os.path.join(staged, "summary.json"), "w") as f:
            f.write("new")
        assert (out / "summary.json").read_text() == "old"  # untouched until the rename
    assert os.listdir(out) == ["summary.json"] and (out / "summary.json").read_text() == "new"
    assert os.listdir(tmp_path) == ["mc"]


@pytest.mark.parametrize("failure", [RuntimeError, KeyboardInterrupt, "exit code"])
def test_a_failed_run_leaves_the_old_outputs_as_they_were(tmp_path, failure):
    gains, plots = tmp_path / "gains.json", tmp_path / "gains_tune"
    gains.write_text("old gains")
    plots.mkdir()
    (plots / "loss.png").write_text("old plot")
    new_dir = tmp_path / "new" / "deeper"
    expect = contextlib.nullcontext() if failure == "exit code" else pytest.raises(failure)
    with expect:
        with OutputTransaction([gains, plots, new_dir / "x.csv"], force=True) as tx:
            os.makedirs(tx.staged(plots))
            for name in ("loss.png", "tracking.png"):
                with open(os.path.join(tx.staged(plots), name), "w") as f:
                    f.write("new plot")
            os.makedirs(os.path.dirname(tx.staged(new_dir / "x.csv")))
            with open(tx.staged(new_dir / "x.csv"), "w") as f:
                f.write("half")
            if failure == "exit code":
                tx.fail()
            else:
                raise failure()
    assert gains.read_text() == "old gains"
    assert os.listdir(plots) == ["loss.png"] and (plots / "loss.png").read_text() == "old plot"
    assert sorted(os.listdir(tmp_path)) == ["gains.json", "gains_tune"]  # no "new/"


def test_force_never_replaces_the_current_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(OutputExistsError, match="holds the current folder"):
        with OutputTransaction([tmp_path], force=True):
            pass
    assert os.path.isdir(tmp_path)


# --- Ctrl-C --------------------------------------------------------------------------------

@pytest.mark.slow
def test_ctrl_c_exits_130_with_one_line_and_keeps_the_old_outputs(tmp_path):
    """A real SIGINT to ``fivebar tune --force`` while it runs: exit 130, the last line
    ``fivebar tune: interrupted``, no traceback, and the outputs it was replacing intact."""
    gains, plots = tmp_path / "gains.json", tmp_path / "gains_tune"
    gains.write_text('{"kp": [1, 1], "kv": [1, 1], "ki": [0, 0]}')
    plots.mkdir()
    (plots / "envelope.png").write_text("old")
    env = dict(os.environ, FIVEBAR_PROGRESS="1")  # the bar says when the run is under way
    proc = subprocess.Popen(
        [sys.executable, "-m", "fivebar_jax.cli.main", "--no-cache", "tune", "--params",
         "virtual", "--out", str(gains), "--force", "--steps", "50", "--periods", "4",
         "--duration", "0.5", "--eval-duration", "0.5", "--encoder-phases", "1",
         "--integrator", "euler", "--margin-samples", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True, cwd=tmp_path,
        # a shell's background job ignores SIGINT, and the child would inherit that
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    seen = ""
    deadline = time.monotonic() + 300
    while "compiling" not in seen and time.monotonic() < deadline:
        ch = proc.stderr.read(1)
        if not ch:
            break
        seen += ch
    assert "compiling" in seen, seen
    time.sleep(2.0)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=300)
    err = seen + err
    assert proc.returncode == 130, err[-2000:]
    assert err.rstrip().splitlines()[-1] == "fivebar tune: interrupted"
    assert "Traceback" not in err
    assert gains.read_text() == '{"kp": [1, 1], "kv": [1, 1], "ki": [0, 0]}'
    assert os.listdir(plots) == ["envelope.png"]
    assert sorted(os.listdir(tmp_path)) == ["gains.json", "gains_tune"]


# --- the log reader's memory ---------------------------------------------------------------

# The peak resident memory of the child process itself: VmHWM of its own address space.
# (ru_maxrss is no good here: Linux carries the parent's high-water mark over fork and exec,
# so a child of this test process would start at pytest's resident size.)
PEAK_RSS = ("def peak_rss():\n"
            "    for line in open('/proc/self/status'):\n"
            "        if line.startswith('VmHWM:'):\n"
            "            return int(line.split()[1]) * 1024\n")


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="needs Linux /proc")
def test_log_reader_memory_does_not_hold_the_files_text(tmp_path):
    """Parsing a 400,000-row log (about 24 MB of text) grows the process by about its float
    array (5 columns x 8 bytes = 16 MB), the line numbers and one chunk, not by the text held
    as Python strings (the reader that held every line grew by about 650 bytes a row:
    260 MB here)."""
    import numpy as np

    rows = 400_000
    t = np.arange(rows) * 1e-3
    path = tmp_path / "long.csv"
    with open(path, "w") as f:
        f.write("t,theta2,theta5,tau2,tau5\n")
        np.savetxt(f, np.column_stack([t, 1.9 + 0.1 * np.sin(t), 1.2 + 0.1 * np.cos(t),
                                       0.1 * np.sin(t), 0.1 * np.cos(t)]),
                   delimiter=",", fmt="%.10g")
    code = (PEAK_RSS + "import sys\n"
            "from fivebar_jax.identification.logio import _parse_csv\n"
            "before = peak_rss()\n"
            "names, data, lines = _parse_csv(sys.argv[1])\n"
            "print(data.shape[0], data.shape[1], peak_rss() - before)\n")
    res = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True,
                         text=True, check=True)
    n, columns, grown = (int(x) for x in res.stdout.split())
    assert (n, columns) == (rows, 5)
    # 40 bytes a row of floats, 4 of line numbers, one chunk's text (a few MB)
    assert grown < 50 * rows + 30e6, f"{grown / 1e6:.0f} MB for {rows} rows"


IDENTIFY_ROWS = 1_000_000
# growth of `fivebar identify`'s peak resident memory on that log over its growth on the 8 s log
# it repeats (both runs with the same private, warmed compilation cache: what the log's length
# costs, without the compilation's share, which depends on the cache's state). The streamed
# identification holds a window of rows and the compressed equations whatever the log's length
# (docs/performance.md, "Memory of fivebar identify"): the bound is the one asked for 10 M rows,
# and holding the whole log's rows again exceeds it at 1 M
IDENTIFY_GROWTH_BOUND = 100e6

IDENTIFY_GROWTH = (PEAK_RSS + "import sys, jax\n"
                   "jax.config.update('jax_enable_x64', True)\n"
                   "import fivebar_jax.identification.pipeline\n"
                   "from fivebar_jax.cli import main\n"
                   "before = peak_rss()\n"
                   "rc = main.main(['identify', sys.argv[1], '--out', sys.argv[2], '--force'])\n"
                   "print('GROWTH', rc, peak_rss() - before)\n")


def _identify_growth(log, out, cache_home):
    """(peak resident memory growth [bytes] of `fivebar identify LOG` in a fresh process over
    its imports, its stdout), with ``cache_home`` as XDG_CACHE_HOME."""
    env = dict(os.environ, XDG_CACHE_HOME=str(cache_home))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    res = subprocess.run([sys.executable, "-c", IDENTIFY_GROWTH, str(log), str(out)],
                         capture_output=True, text=True, check=False, env=env)
    assert res.returncode == 0, res.stderr[-2000:]
    line = [x for x in res.stdout.splitlines() if x.startswith("GROWTH")][-1]
    _, rc, grown = line.split()
    assert int(rc) == 0
    assert "identified 15 base parameters" in res.stdout
    return int(grown), res.stdout


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="needs Linux /proc")
def test_identify_memory_on_a_million_row_log(tmp_path):
    """`fivebar identify` on a 1,000,000-row log (1,000 s at 1 kHz: a generated 8 s run
    repeated) identifies the 15 base parameters and grows the process by less than
    ``IDENTIFY_GROWTH_BOUND`` more than on the 8 s run alone."""
    import jax

    from fivebar_jax.identification import generate as gen

    jax.config.update("jax_enable_x64", True)
    run = gen.generate_logs(tmp_path / "run", n_runs=1, duration=8.0, seed=0)[0]
    short, long = tmp_path / "short.csv", tmp_path / "long.csv"
    run_rows = gen.write_repeated_log(short, None, run)
    gen.write_repeated_log(long, IDENTIFY_ROWS, run)
    cache = tmp_path / "cache"
    for path in (short, long):  # fills the cache with every program both runs compile
        _identify_growth(path, tmp_path / "warm.json", cache)
    grown_short, _ = _identify_growth(short, tmp_path / "short.json", cache)
    grown_long, _ = _identify_growth(long, tmp_path / "long.json", cache)
    extra = grown_long - grown_short
    assert extra < IDENTIFY_GROWTH_BOUND, (
        f"{extra / 1e6:.0f} MB more for {IDENTIFY_ROWS} rows than for {run_rows} "
        f"({grown_long / 1e6:.0f} MB vs {grown_short / 1e6:.0f} MB)")


# --- scale sanity of identified params ----------------------------------------------------

def test_implausible_identified_params_are_refused_with_the_range():
    import jax.numpy as jnp

    from fivebar_jax.identification.pipeline import check_plausible, default_prior

    prior = default_prior()
    check_plausible(prior, prior)
    heavy = prior.replace(mass=jnp.asarray(prior.mass).at[1].set(27.0))  # kg
    with pytest.raises(ValueError) as info:
        check_plausible(heavy, prior)
    assert str(info.value).startswith("identified mass of link 3 = 27 kg is ")
    assert "(plausible: 0.01 to 100 x the prior)" in str(info.value)
    light = prior.replace(actuators=prior.actuators.replace(
        armature=jnp.asarray(prior.actuators.armature) * 1e-3))
    with pytest.raises(ValueError, match=r"identified armature of joint 2 = 1.46e-05 kg m\^2 "
                                         r"is 0.001 x the prior's 0.0146 kg m\^2"):
        check_plausible(light, prior)


def test_a_log_without_torque_is_refused(tmp_path):
    import numpy as np

    from fivebar_jax.identification.logio import validate_log
    from fivebar_jax.io.log_csv import write_log
    from fivebar_jax.model.params import FiveBarParams

    t = np.arange(300) / 1000.0
    write_log(tmp_path / "log.csv", {"t": t, "theta2": 1.9 + 0.1 * np.sin(t),
                                     "theta5": 1.2 + 0.1 * np.cos(t),
                                     "tau2": 0 * t, "tau5": 0 * t})
    log, problems = validate_log(tmp_path / "log.csv", FiveBarParams.paper())
    assert log is None
    assert problems == ["tau2 and tau5 are zero in every row: no torque to identify from"]


@pytest.mark.slow
def test_identify_refuses_torque_logged_in_the_wrong_unit(tmp_path, capsys):
    """Torque logged 1000x too small (mN m written as N m): the fit's masses and armature
    come out about 1000x too small, and identify refuses them naming one, exit 2, nothing
    written; the same logs in N m identify."""
    import numpy as np

    from fivebar_jax.identification.generate import generate_logs

    logs = generate_logs(tmp_path / "logs", n_runs=3, duration=2.0, seed=0)
    scaled = []
    for path in logs:
        lines = [x for x in open(path).read().splitlines() if not x.startswith("#")]
        names = lines[0].split(",")
        data = np.loadtxt(lines[1:], delimiter=",")
        data[:, [names.index("tau2"), names.index("tau5")]] *= 1e-3
        out = tmp_path / ("mNm_" + os.path.basename(path))
        with open(out, "w") as f:
            f.write(lines[0] + "\n")
            np.savetxt(f, data, delimiter=",", fmt="%.17g")
        scaled.append(str(out))
    assert cli.main(["identify", *scaled, "--out", str(tmp_path / "bad" / "p.json")]) == 2
    err = _one_line_error(capsys, "identify")
    assert "x the prior's" in err and "not plausible (plausible: 0.01 to 100 x the prior)" in err
    assert not (tmp_path / "bad").exists()
    assert cli.main(["identify", *logs, "--out", str(tmp_path / "good" / "p.json")]) == 0


@pytest.mark.parametrize("column, needle", [
    ({"scale": True}, "columns.theta2.scale: expected a number, got true"),
    ({"offset": "0.1"}, 'columns.theta2.offset: expected a number, got "0.1"'),
    ({"index": True}, "columns.theta2: index must be an integer >= 0"),
])
def test_bag_mapping_types_are_strict(tmp_path, column, needle):
    import yaml

    from fivebar_jax.io.rosbag import BagError, read_mapping

    source = {"topic": "/joint_states", "field": "position", "joint": "j2"}
    columns = {c: dict(source) for c in ("theta2", "theta5", "tau2", "tau5")}
    columns["theta2"].pop("joint")
    columns["theta2"] |= {"index": 0} if "index" not in column else {}
    columns["theta2"] |= column
    path = tmp_path / "map.yaml"
    path.write_text(yaml.safe_dump({"columns": columns}))
    with pytest.raises(BagError) as info:
        read_mapping(path)
    assert needle in str(info.value)
    columns["theta2"] = {**source}
    path.write_text(yaml.safe_dump({"columns": columns}))
    assert read_mapping(path).columns["theta2"].scale == 1.0


def test_force_never_replaces_an_input(tmp_path, capsys):
    """``fivebar simulate --trajectory runs/path.csv --out runs --force`` would delete its own
    input: refused."""
    runs = tmp_path / "runs"
    runs.mkdir()
    path = runs / "path.csv"
    path.write_text("t,theta2,theta5\n0,0.6,2.5\n1,0.6,2.5\n")
    assert cli.main(["simulate", "--trajectory", str(path), "--out", str(runs), "--force"]) == 2
    assert "is (or holds) the input" in _one_line_error(capsys, "simulate")
    assert path.exists()


@pytest.mark.slow
def test_a_rerun_with_force_leaves_no_stale_file(tmp_path, capsys):
    """A folder command re-run with --force: the folder holds only this run's files (an
    earlier run's envelope.png does not stay next to the new summary)."""
    out = tmp_path / "sim"
    argv = ["simulate", "--out", str(out), "--duration", "0.05", "--substeps", "1"]
    assert cli.main(argv) == 0
    first = sorted(os.listdir(out))
    (out / "envelope.png").write_text("an earlier run's figure")
    assert cli.main(argv) == 2
    assert "sim exists (folder); give --force" in _one_line_error(capsys, "simulate")
    assert (out / "envelope.png").exists()
    assert cli.main(argv + ["--force"]) == 0
    assert sorted(os.listdir(out)) == first
    assert sorted(os.listdir(tmp_path)) == ["sim"]
