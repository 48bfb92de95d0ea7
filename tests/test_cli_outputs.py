"""Outputs are all or nothing (``io.outputs``): a command writes into a temporary folder beside
its outputs, renamed into place at the end; a failure at its last step, Ctrl-C or SIGTERM
leaves the folder exactly as it was (every byte of the old outputs, no temporary folder), and
the files it writes record their final paths, not the temporary ones.

Each command family gets a failure injected late (its last write raising, in the same
process); SIGTERM goes to real ``fivebar tune`` / ``fivebar identify`` processes."""

import argparse
import importlib
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from fivebar_jax.cli import main as cli
from fivebar_jax.io import outputs as out_mod
from fivebar_jax.io.atomic import write_json_atomic
from fivebar_jax.io.outputs import OutputExistsError, OutputTransaction, final_path


def _tree(root) -> dict:
    """Every entry under ``root`` (hidden ones too): relative path -> bytes, or "<dir>"."""
    found = {}
    for folder, dirs, names in os.walk(root):
        for d in dirs:
            found[os.path.relpath(os.path.join(folder, d), root)] = "<dir>"
        for n in names:
            path = os.path.join(folder, n)
            with open(path, "rb") as f:
                found[os.path.relpath(path, root)] = f.read()
    return found


def _no_staging_text(root):
    """No file under ``root`` names a temporary folder (``.NAME.tmp-HOST-PID-XXXX``)."""
    for rel, data in _tree(root).items():
        assert ".tmp-" not in rel, rel
        if data != "<dir>" and not rel.endswith((".png", ".gif")):
            assert b".tmp-" not in data, rel


# --- the transaction itself ----------------------------------------------------------------

def test_staged_outputs_appear_only_at_the_end_and_record_final_paths(tmp_path, monkeypatch):
    """A folder holding a file output (tune's plots folder with its gains JSON), a file in a
    folder that does not exist yet, and a file written beside the listed ones: all staged in
    temporary folders next to them, nothing at the final paths until the end, the JSON
    written records the final paths (relative and absolute), then exactly the new files."""
    monkeypatch.chdir(tmp_path)
    plots, gains, deep = "runs/tune", "runs/tune/gains.json", "new/deeper/x.csv"
    os.makedirs("runs")
    with OutputTransaction([gains, plots, deep]) as tx:
        assert tx.staged(gains) == os.path.join(tx.staged(plots), "gains.json")
        assert os.path.dirname(os.path.dirname(tx.staged(plots))) == "runs"
        assert not os.path.exists("new")  # made inside the temporary folder, at the end
        assert os.path.dirname(tx.staged(deep)).endswith(os.path.join("new", "deeper"))
        assert os.path.isabs(tx.staged(os.path.abspath(gains)))
        args = tx.redirect(argparse.Namespace(
            out=gains, plots=os.path.abspath(plots), logs=[deep, "in.csv"], command="tune"))
        assert args.out == tx.staged(gains) and args.plots == tx.staged(os.path.abspath(plots))
        assert args.logs == [tx.staged(deep), "in.csv"] and args.command == "tune"
        os.makedirs(tx.staged(plots))
        write_json_atomic(tx.staged(gains), {
            "figures": [tx.staged("runs/tune/loss.png"),
                        os.path.abspath(tx.staged("runs/tune/loss.png"))],
            "note": f"wrote {tx.staged(deep)}", "input": "in.csv"})
        os.makedirs(os.path.dirname(tx.staged(deep)))
        with open(tx.staged(deep), "w") as f:
            f.write("x\n")
        beside = os.path.join(os.path.dirname(tx.staged(deep)), "x_seg2.csv")
        with open(beside, "w") as f:  # beside the listed ones, as convert's segments
            f.write("y\n")
        assert final_path(tx.staged(plots)) == plots
        assert not os.path.exists(plots) and not os.path.exists(deep)
    doc = json.loads(open(gains).read())
    assert doc == {"figures": ["runs/tune/loss.png", str(tmp_path / "runs/tune/loss.png")],
                   "note": "wrote new/deeper/x.csv", "input": "in.csv"}
    assert sorted(_tree(".")) == ["new", "new/deeper", "new/deeper/x.csv",
                                  "new/deeper/x_seg2.csv", "runs", "runs/tune",
                                  "runs/tune/gains.json"]
    assert final_path(tx.staged(plots)) == tx.staged(plots)  # closed: no longer mapped


def test_nested_transactions_map_through_both_folders(tmp_path):
    """The pipeline's stages: a transaction inside another one's staged folder; a path of the
    inner one maps to the outer one's final folder."""
    run = tmp_path / "run"
    with OutputTransaction([run]) as outer:
        inner_out = os.path.join(outer.staged(run), "identify", "params.json")
        with OutputTransaction([inner_out]) as inner:
            path = inner.staged(inner_out)
            assert final_path(path) == str(run / "identify" / "params.json")
            write_json_atomic(path, {"report": path})
        assert os.path.exists(inner_out) and not run.exists()
    assert json.loads((run / "identify" / "params.json").read_text()) == {
        "report": str(run / "identify" / "params.json")}
    assert sorted(_tree(tmp_path)) == ["run", "run/identify", "run/identify/params.json"]


def test_a_file_written_beside_the_outputs_never_replaces_one(tmp_path):
    """An unlisted file whose final path exists is refused at the end, and the run leaves
    everything as it was."""
    (tmp_path / "log_seg2.csv").write_text("someone's file")
    before = _tree(tmp_path)
    with pytest.raises(OutputExistsError, match="log_seg2.csv exists; not replacing it"):
        with OutputTransaction([tmp_path / "log.csv"], force=True) as tx:
            folder = os.path.dirname(tx.staged(tmp_path / "log.csv"))
            for name in ("log.csv", "log_seg2.csv"):
                with open(os.path.join(folder, name), "w") as f:
                    f.write("new")
    assert _tree(tmp_path) == before


def test_signals_are_held_while_the_outputs_are_renamed():
    """SIGTERM during the renames runs its handler only once they are done."""
    seen = []
    old = signal.signal(signal.SIGTERM, lambda s, f: seen.append(s))
    try:
        with out_mod._signals_held() as came:
            signal.raise_signal(signal.SIGTERM)
            time.sleep(0.01)
            assert seen == [] and came == [signal.SIGTERM]
        out_mod._deliver(came)
        assert seen == [signal.SIGTERM]
    finally:
        signal.signal(signal.SIGTERM, old)


def test_an_interrupt_while_the_transaction_starts_leaves_no_folder(tmp_path, monkeypatch):
    """Ctrl-C held while the temporary folders are made is delivered after entry's rollback:
    no temporary folder, no open transaction (the with-block and __exit__ never run)."""
    real = out_mod.remove_stale_stages
    # Ctrl-C's own handler (an xdist worker ignores SIGINT: nothing would be held)
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    monkeypatch.setattr(out_mod, "_OPEN", [])

    def interrupted(*a):
        signal.raise_signal(signal.SIGINT)  # held: delivered at the end of __enter__
        return real(*a)

    monkeypatch.setattr(out_mod, "remove_stale_stages", interrupted)
    try:
        with pytest.raises(KeyboardInterrupt):
            with OutputTransaction([str(tmp_path / "out.json")]):
                raise AssertionError("the block ran")
    finally:
        signal.signal(signal.SIGINT, old)
    assert os.listdir(tmp_path) == [] and out_mod._OPEN == []


def test_force_never_puts_a_file_where_a_folder_was(tmp_path):
    """--force replaces a file by a file and a folder by a folder: a run that wrote a file at
    a folder's path is refused at the end, the folder as it was, no temporary folder left."""
    folder = tmp_path / "results"
    folder.mkdir()
    (folder / "other_run.csv").write_text("keep")
    before = _tree(tmp_path)
    with pytest.raises(OutputExistsError, match="is a folder and this run wrote a file"):
        with OutputTransaction([str(folder)], force=True) as tx:
            with open(tx.staged(str(folder)), "w") as f:
                f.write("{}")
    assert _tree(tmp_path) == before


def test_identify_refuses_a_folder_as_its_params_file(tmp_path, capsys):
    """`identify --out DIR --force` with DIR a folder: one line, exit 2, DIR untouched (the
    check sees the real path, not the staged one)."""
    folder = tmp_path / "results"
    folder.mkdir()
    (folder / "other_run.csv").write_text("keep")
    log = tmp_path / "log.csv"
    log.write_text("t,theta2,theta5,tau2,tau5\n")
    before = _tree(tmp_path)
    assert cli.main(["identify", str(log), "--out", str(folder), "--force"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fivebar identify: error: --out ") and "is a folder" in err, err
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("argv", [
    ["tune", "--params", "virtual", "--init", "{g}", "--out", "{g}", "--force"],
    ["identify", "{g}", "--out", "{g}", "--force"],
])
def test_an_output_that_is_also_an_input_is_refused(tmp_path, capsys, argv):
    g = tmp_path / "g.json"
    g.write_text('{"kp": [100, 100], "kv": [20, 20], "ki": [10, 10]}')
    before = _tree(tmp_path)
    assert cli.main([a.format(g=g) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"fivebar {argv[0]}: error: ") and "\n" not in err, err
    assert "an output cannot also be an input" in err and "--out" in err, err
    assert _tree(tmp_path) == before


_STAGING_CHILD = """
import sys, time
from fivebar_jax.io.outputs import OutputTransaction
with OutputTransaction([sys.argv[1]]) as tx:
    with open(tx.staged(sys.argv[1]), "w") as f:
        f.write("half")
    print("staged", flush=True)
    time.sleep(300)
"""


def test_the_next_run_removes_what_a_run_killed_outright_left(tmp_path, capsys):
    """SIGKILL (the OOM killer) leaves a run no moment to clean up: its temporary folder stays
    beside the output until the next run on that output, which deletes it and writes the
    outputs whole. The temporary folder of a run still going, or of another host, stays."""
    out = tmp_path / "run"

    def start():
        p = subprocess.Popen([sys.executable, "-c", _STAGING_CHILD, str(out)],
                             stdout=subprocess.PIPE, text=True)
        assert p.stdout.readline().strip() == "staged"
        return p

    def stages():
        return {n for n in os.listdir(tmp_path) if ".tmp-" in n}

    killed, running = start(), start()
    try:
        stage_of_running = stages()
        killed.kill()
        killed.wait()
        stage_of_running -= {n for n in stages() if f"-{killed.pid}-" in n}
        assert len(stages()) == 2 and len(stage_of_running) == 1
        elsewhere = f".run.tmp-otherhost-{killed.pid}-abcd1234"
        (tmp_path / elsewhere).mkdir()
        assert cli.main(["simulate", "--out", str(out), "--duration", "0.05",
                         "--substeps", "1"]) == 0
        capsys.readouterr()
        assert stages() == stage_of_running | {elsewhere}
        assert out.is_dir() and sorted(os.listdir(out))  # the new run's outputs
    finally:
        running.kill()
        running.wait()


# --- a failure at a command's last step ------------------------------------------------------

def _raise_on_call(monkeypatch, target, n=1, exc=OSError(28, "No space left on device")):
    """Make ``target`` (module.attr) raise ``exc`` on its n-th call (the earlier ones run)."""
    module_name, attr = target.rsplit(".", 1)
    module = importlib.import_module(module_name)
    real, calls = getattr(module, attr), []

    def failing(*a, **kw):
        calls.append(a)
        if len(calls) == n:
            raise exc
        return real(*a, **kw)

    monkeypatch.setattr(module, attr, failing)
    return calls


def _old_outputs(paths):
    """Stand-ins for an earlier run's outputs (a file, or a folder with a file)."""
    for p in paths:
        if p.suffix:
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(b"old " + p.name.encode() + b"\x00\xff")
        else:
            p.mkdir(parents=True)
            (p / "summary.json").write_text('{"old": true}')


def _fails_and_keeps_everything(tmp_path, capsys, argv, command, needle="No space left",
                                first=None):
    """``fivebar ARGV`` fails (exit 2) with one line (two for a pipeline stage: the stage's,
    starting ``first``, then the pipeline's), and every file under tmp_path is as it was."""
    before = _tree(tmp_path)
    assert cli.main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == (1 if first is None else 2), lines
    assert first is None or lines[0].startswith(first), lines
    assert lines[-1].startswith(f"fivebar {command}: error: "), lines
    assert needle in lines[0]
    assert _tree(tmp_path) == before  # old outputs byte-identical, no temporary folder


@pytest.mark.parametrize("old", [False, True], ids=["fresh", "force"])
def test_simulate_failing_at_its_summary_leaves_nothing(tmp_path, capsys, monkeypatch, old):
    out = tmp_path / "runs" / "sim"
    if old:
        _old_outputs([out])
    calls = _raise_on_call(monkeypatch, "fivebar_jax.io.summary_json.write_summary")
    _fails_and_keeps_everything(
        tmp_path, capsys, ["simulate", "--out", str(out), "--duration", "0.05", "--substeps",
                           "1"] + (["--force"] if old else []), "simulate")
    assert len(calls) == 1  # the log and the figures were written before it
    assert not (tmp_path / "runs").exists() or old


@pytest.mark.parametrize("old", [False, True], ids=["fresh", "force"])
def test_export_failing_at_its_summary_leaves_nothing(tmp_path, capsys, monkeypatch, params_doc,
                                                      gains_doc, old):
    p, g = tmp_path / "p.json", tmp_path / "g.json"
    p.write_text(json.dumps(params_doc))
    g.write_text(json.dumps(gains_doc))
    robot = tmp_path / "robot"
    files = [robot / "gains.toml", robot / "gains.h", robot / "gains.yaml"]
    if old:
        _old_outputs(files + [robot / "gains_summary.json"])
    else:
        robot.mkdir()
    _raise_on_call(monkeypatch, "fivebar_jax.io.summary_json.write_summary")
    _fails_and_keeps_everything(
        tmp_path, capsys, ["export", "--gains", str(g), "--params", str(p), "--out",
                           str(files[0]), "--header", str(files[1]), "--ros2-yaml",
                           str(files[2])] + (["--force"] if old else []), "export")


def test_convert_failing_at_the_second_segment_leaves_no_segment(tmp_path, capsys,
                                                                  monkeypatch):
    """A bag with a gap converts to two segments; the second one's write fails (disk full):
    neither segment nor sidecar stays, and an earlier conversion's files stay as they were."""
    pytest.importorskip("rosbags")
    from test_rosbag import MAPPING, T0_NS, _joint_state, _write_bag

    t = np.arange(1000) * 1e-3
    t = t[(t < 0.4) | (t > 0.45)]  # a 50 ms gap: two segments
    msgs = [(T0_NS + int(round(tk * 1e9)),
             _joint_state(T0_NS + int(round(tk * 1e9)),
                          [0.8 + 0.1 * np.sin(tk), 2.3 + 0.1 * np.cos(tk)], [0.1, 100.0]))
            for tk in t]
    bag = _write_bag(tmp_path / "bag", "mcap", {"/joint_states": msgs})
    mapping = tmp_path / "map.yaml"
    mapping.write_text(MAPPING)
    out = tmp_path / "logs" / "log.csv"
    argv = ["convert", str(bag), "--mapping", str(mapping), "--out", str(out)]
    assert cli.main(argv) == 0  # the earlier conversion: both segments
    capsys.readouterr()
    assert sorted(os.listdir(out.parent)) == ["log_seg1.csv", "log_seg1.json", "log_seg2.csv",
                                              "log_seg2.json"]
    _no_staging_text(out.parent)
    calls = _raise_on_call(monkeypatch, "fivebar_jax.io.rosbag.write_log", n=2)
    _fails_and_keeps_everything(tmp_path, capsys, argv + ["--force"], "convert")
    assert len(calls) == 2
    (tmp_path / "logs").rename(tmp_path / "kept")
    calls.clear()
    before = _tree(tmp_path)
    assert cli.main(argv) == 2  # a fresh conversion failing at its second segment: no folder
    assert _tree(tmp_path) == before and not (tmp_path / "logs").exists()


@pytest.mark.parametrize("old", [False, True], ids=["fresh", "force"])
def test_report_failing_after_its_animation_leaves_nothing(tmp_path, capsys, monkeypatch, old):
    """The animation is written, the HTML fails: neither stays (and a report an earlier run
    wrote stays as it was)."""
    from fivebar_jax.io.log_csv import write_log

    run = tmp_path / "run"
    t = np.arange(4) * 0.1
    write_log(run / "log.csv", {"t": t, "theta2": 1.9 + 0.01 * t, "theta5": 1.2 + 0.01 * t,
                                "tau2": 0 * t, "tau5": 0 * t})
    if old:
        _old_outputs([run / "report.html", run / "report_animation.gif"])
    animations = _raise_on_call(monkeypatch, "fivebar_jax.plots.animation.animate_robot",
                                n=0)
    _raise_on_call(monkeypatch, "fivebar_jax.plots.report.render_html")
    _fails_and_keeps_everything(tmp_path, capsys,
                                ["report", str(run)] + (["--force"] if old else []), "report")
    assert len(animations) == 1  # the animation was written (staged) before the failure


def test_a_command_that_succeeds_records_and_prints_final_paths(tmp_path, capsys, params_doc,
                                                                gains_doc):
    """simulate and export: the summaries name the final files, which exist; what the
    commands print names them too; no file mentions a temporary folder."""
    sim = tmp_path / "sim"
    assert cli.main(["simulate", "--out", str(sim), "--duration", "0.05", "--substeps",
                     "1"]) == 0
    summary = json.loads((sim / "summary.json").read_text())
    assert summary["log"] == str(sim / "log.csv")
    assert summary["figures"] and all(os.path.isfile(f) and f.startswith(str(sim))
                                      for f in summary["figures"])
    p, g = tmp_path / "p.json", tmp_path / "g.json"
    p.write_text(json.dumps(params_doc))
    g.write_text(json.dumps(gains_doc))
    robot = tmp_path / "robot"
    assert cli.main(["export", "--gains", str(g), "--params", str(p), "--out",
                     str(robot / "gains.toml"), "--header", str(robot / "gains.h")]) == 0
    exported = json.loads((robot / "gains_summary.json").read_text())
    assert exported["files"] == [str(robot / "gains.toml"), str(robot / "gains.h")]
    printed = capsys.readouterr().out
    assert f"wrote {sim}/" in printed and f"wrote {robot / 'gains.toml'}, " in printed
    assert ".tmp-" not in printed
    _no_staging_text(tmp_path)


# --- SIGTERM --------------------------------------------------------------------------------

def test_sigterm_is_one_line_exit_143_and_keeps_the_old_outputs(tmp_path, capsys, monkeypatch):
    """SIGTERM to the process while ``fivebar simulate --force`` writes its outputs (sent by
    itself, at its summary): exit 143, one line, the old folder as it was."""
    out = tmp_path / "sim"
    _old_outputs([out])
    from fivebar_jax.io.summary_json import write_summary as real

    def terminated(*a, **kw):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.5)  # the handler raises at the next bytecode, well before this ends
        return real(*a, **kw)

    monkeypatch.setattr("fivebar_jax.io.summary_json.write_summary", terminated)
    before = _tree(tmp_path)
    assert cli.main(["simulate", "--out", str(out), "--duration", "0.05", "--substeps", "1",
                     "--force"]) == 143
    assert capsys.readouterr().err.strip() == "fivebar simulate: interrupted (SIGTERM)"
    assert _tree(tmp_path) == before
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # main() put it back


def _terminate_when_under_way(argv, cwd, ready="compiling", delay=2.0):
    """Start ``fivebar ARGV``, send SIGTERM ``delay`` s after ``ready`` shows on its stderr;
    return (exit code, stderr)."""
    env = dict(os.environ, FIVEBAR_PROGRESS="1")  # the bar says when the run is under way
    proc = subprocess.Popen([sys.executable, "-m", "fivebar_jax.cli.main", "--no-cache", *argv],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True,
                            cwd=cwd)
    seen = ""
    deadline = time.monotonic() + 300
    while ready not in seen and time.monotonic() < deadline:
        ch = proc.stderr.read(1)
        if not ch:
            break
        seen += ch
    assert ready in seen, seen
    time.sleep(delay)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    return proc.returncode, seen + err


def _one_interrupt_line(err, command):
    assert "Traceback" not in err
    lines = [x for x in err.replace("\r", "\n").splitlines() if x.startswith("fivebar ")]
    assert lines == [f"fivebar {command}: interrupted (SIGTERM)"], err[-2000:]
    assert err.rstrip().splitlines()[-1] == lines[0]


@pytest.mark.slow
def test_sigterm_to_tune_exits_143_with_one_line_and_no_partial_outputs(tmp_path):
    gains, plots = tmp_path / "gains.json", tmp_path / "gains_tune"
    _old_outputs([gains, plots])
    before = _tree(tmp_path)
    code, err = _terminate_when_under_way(
        ["tune", "--params", "virtual", "--out", str(gains), "--force", "--steps", "50",
         "--periods", "4", "--duration", "0.5", "--eval-duration", "0.5", "--encoder-phases",
         "1", "--integrator", "euler", "--margin-samples", "2"], tmp_path)
    assert code == 143, err[-2000:]
    _one_interrupt_line(err, "tune")
    assert _tree(tmp_path) == before


@pytest.mark.slow
def test_sigterm_to_identify_exits_143_with_one_line_and_no_partial_outputs(tmp_path):
    """Mid-way through the output-error refinement (its bar), with an earlier run's params,
    report and plots in place: those stay, nothing of the new run does."""
    from fivebar_jax.identification.generate import generate_logs

    logs = generate_logs(tmp_path / "logs", n_runs=2, duration=2.0, seed=0)
    out = tmp_path / "id" / "params.json"
    _old_outputs([out, tmp_path / "id" / "params.report.json", tmp_path / "id" /
                  "params_plots"])
    before = _tree(tmp_path)
    code, err = _terminate_when_under_way(
        ["identify", *logs, "--method", "oe", "--oe-iterations", "200", "--out", str(out),
         "--force"], tmp_path)
    assert code == 143, err[-2000:]
    _one_interrupt_line(err, "identify")
    assert _tree(tmp_path) == before


# --- the heavier command families -----------------------------------------------------------

@pytest.mark.slow
def test_identify_failing_at_its_params_file_leaves_nothing(tmp_path, capsys, monkeypatch):
    """The report and the plots are written, then the params JSON fails."""
    from fivebar_jax.identification.generate import generate_logs

    logs = generate_logs(tmp_path / "logs", n_runs=2, duration=2.0, seed=0)
    out = tmp_path / "id" / "params.json"
    _old_outputs([out, tmp_path / "id" / "params.report.json"])
    calls = _raise_on_call(monkeypatch, "fivebar_jax.io.params_json.save_params")
    _fails_and_keeps_everything(tmp_path, capsys,
                                ["identify", *logs, "--out", str(out), "--force"], "identify")
    assert len(calls) == 1


@pytest.mark.slow
def test_montecarlo_failing_at_its_summary_leaves_nothing(tmp_path, capsys, monkeypatch,
                                                          gains_doc):
    g = tmp_path / "g.json"
    g.write_text(json.dumps(gains_doc))
    out = tmp_path / "mc"
    _old_outputs([out])
    _raise_on_call(monkeypatch, "fivebar_jax.io.summary_json.write_summary")
    _fails_and_keeps_everything(
        tmp_path, capsys, ["montecarlo", "--params", "virtual", "--gains", str(g), "--n", "4",
                           "--duration", "0.05", "--traces", "2", "--integrator", "euler",
                           "--out", str(out), "--force"], "montecarlo")


@pytest.mark.slow
def test_pipeline_failing_at_a_later_stage_leaves_nothing(tmp_path, capsys, monkeypatch):
    """The logs and the identify stage are done (the stage's own outputs renamed into the
    pipeline's temporary folder), then the tune stage fails: the old run folder stays as it
    was, nothing of the new one does."""
    out = tmp_path / "pipeline"
    _old_outputs([out])
    seen = []

    def tune_fails(args):
        seen.append(sorted(os.listdir(os.path.dirname(args.params))))
        raise ValueError("tune stage failed")

    monkeypatch.setattr("fivebar_jax.cli.tune.run", tune_fails)
    _fails_and_keeps_everything(tmp_path, capsys,
                                ["pipeline", "--quick", "--out", str(out), "--force"],
                                "pipeline", needle="tune stage failed",
                                first="fivebar tune: error: ")
    assert seen == [["params.json", "params.report.json", "params_plots"]]
