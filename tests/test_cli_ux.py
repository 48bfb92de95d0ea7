"""The command line as a person meets it: --version, help without starting JAX (lazy imports,
checked by what a fresh interpreter has imported, not by a timing), help text on every
option, gains to 5 significant digits, export taking the params the gains record and
refusing others, progress bars that say "compiling" first and stay quiet off a terminal,
the params template."""

import argparse
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from fivebar_jax.cli import main as cli
from fivebar_jax.io import gains_json

HEAVY = ("jax", "jaxlib", "matplotlib", "numpy", "scipy", "mujoco", "cvxpy", "rosbags")


def _subcommands():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return parser, sub.choices


def test_help_imports_no_heavy_module():
    code = ("import sys, contextlib, io\n"
            "from fivebar_jax.cli import main\n"
            "for argv in (['--help'], *[[c, '--help'] for c in main.COMMANDS]):\n"
            "    with contextlib.redirect_stdout(io.StringIO()):\n"
            "        try:\n"
            "            main.build_parser().parse_args(argv)\n"
            "        except SystemExit:\n"
            "            pass\n"
            f"print(sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r})))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert res.stdout.strip() == "[]", res.stdout


def test_version():
    res = subprocess.run([sys.executable, "-m", "fivebar_jax.cli.main", "--version"],
                         capture_output=True, text=True, check=True)
    import fivebar_jax

    assert res.stdout.strip() == f"fivebar {fivebar_jax.__version__}"


def test_every_option_has_help():
    _, commands = _subcommands()
    missing = [f"{name} {a.option_strings or a.dest}" for name, p in commands.items()
               for a in p._actions
               if not isinstance(a, argparse._HelpAction) and not (a.help or "").strip()]
    assert not missing, missing
    for name, p in commands.items():
        assert (p.description or "").strip(), name


def test_gains_print_to_five_significant_digits():
    g = {"kp": [123.45678901234567, 100.0], "kv": [999999.9999999995, 0.0012345678],
         "ki": [10.0, 1e-2]}
    assert gains_json.format_gains(g) == ("kp = [123.46, 100], kv = [1e+06, 0.0012346], "
                                          "ki = [10, 0.01]")


@pytest.fixture
def tuned_on_virtual(tmp_path):
    """A gains JSON as tune writes it, tuned with the built-in virtual robot."""
    from fivebar_jax.control.ctc import ControllerConfig, Gains
    from fivebar_jax.model.params import FiveBarParams

    doc = {**Gains.paper_hardware().to_dict(), "controller": ControllerConfig().to_dict(),
           "source": {"params": "virtual", "params_sha256": None,
                      **gains_json.params_source_record("virtual",
                                                        FiveBarParams.virtual_robot(), None)}}
    path = tmp_path / "gains.json"
    path.write_text(json.dumps(doc))
    return path


def test_export_takes_the_params_the_gains_record(tmp_path, tuned_on_virtual, capsys):
    out = tmp_path / "gains.toml"
    assert cli.main(["export", "--gains", str(tuned_on_virtual), "--out", str(out)]) == 0
    from fivebar_jax.export.gainfile import read_gain_file
    from fivebar_jax.model.params import FiveBarParams

    gf = read_gain_file(out)
    np.testing.assert_array_equal(np.asarray(gf.params.actuators.armature),
                                  np.asarray(FiveBarParams.virtual_robot().actuators.armature))
    assert "params virtual" in capsys.readouterr().out


def test_export_refuses_other_params(tmp_path, tuned_on_virtual, capsys):
    from fivebar_jax.io.params_json import save_params
    from fivebar_jax.model.params import FiveBarParams

    other = tmp_path / "paper.json"
    save_params(FiveBarParams.paper(), other)
    out = tmp_path / "out" / "gains.toml"
    code = cli.main(["export", "--gains", str(tuned_on_virtual), "--params", str(other),
                     "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err
    assert "actuators.armature = [0.0, 0.0] differs from the" in err
    assert "the gains were tuned with (virtual)" in err
    assert not (tmp_path / "out").exists()


def test_export_accepts_the_same_params_file(tmp_path):
    """Recorded by SHA-256 of the file: the same bytes pass."""
    from fivebar_jax.control.ctc import Gains
    from fivebar_jax.io.params_json import load_params_and_bytes, save_params
    from fivebar_jax.model.params import FiveBarParams

    path = tmp_path / "p.json"
    save_params(FiveBarParams.virtual_robot(), path)
    params, raw = load_params_and_bytes(path)
    doc = {**Gains.paper_hardware().to_dict(),
           "source": gains_json.params_source_record(str(path), params, raw)}
    gains_json.check_params_match(doc, params, raw, str(path))
    changed = json.loads(raw)
    changed["lengths"][2] = 0.31
    with pytest.raises(ValueError, match=r"lengths = \[0.2, 0.15, 0.31"):
        from fivebar_jax.io.params_json import params_from_dict

        gains_json.check_params_match(doc, params_from_dict(changed), b"{}", "x.json")


def _bar_output(env_value):
    code = ("import time\n"
            "from fivebar_jax.progress import progress\n"
            "bar = progress(total=3, desc='montecarlo')\n"
            "bar.refresh()\n"
            "for _ in range(3):\n"
            "    bar.update(1)\n"
            "bar.close()\n")
    env = {k: v for k, v in os.environ.items() if k != "FIVEBAR_PROGRESS"}
    if env_value is not None:
        env["FIVEBAR_PROGRESS"] = env_value
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, check=True).stderr


def test_progress_quiet_off_a_terminal_and_compiling_first():
    assert _bar_output(None) == ""  # stderr is a pipe here: no bar frames
    forced = _bar_output("1")
    assert "montecarlo: compiling" in forced
    assert forced.index("montecarlo: compiling") < forced.index("3/3")
    last = [f for f in forced.replace("\r", "\n").split("\n") if f.strip()][-1]
    assert last.startswith("montecarlo: 100%") and "compiling" not in last


def test_progress_iterable_counts_after_each_item():
    from fivebar_jax.progress import progress

    assert list(progress(range(5), desc="x", disable=True)) == list(range(5))


def test_params_template_loads_and_documents_every_field(tmp_path):
    out = tmp_path / "mine.json"
    assert cli.main(["params", "--template", str(out), "--lengths", "0.25", "0.18", "0.32",
                     "0.32", "0.18"]) == 0
    import fivebar_jax

    p = fivebar_jax.load_params(out)
    np.testing.assert_allclose(np.asarray(p.lengths), [0.25, 0.18, 0.32, 0.32, 0.18])
    doc = json.loads(out.read_text())
    fields = doc["metadata"]["fields"]
    for key, value in doc.items():
        if key in ("schema", "metadata"):
            continue
        if key == "actuators":
            assert all(f"actuators.{k}" in fields for k in value)
        else:
            assert key in fields, key


def test_params_template_refuses_an_impossible_geometry(tmp_path, capsys):
    code = cli.main(["params", "--template", str(tmp_path / "t.json"), "--lengths", "2",
                     "0.1", "0.1", "0.1", "0.1"])
    assert code == 2 and "the loop can never close" in capsys.readouterr().err
    assert not (tmp_path / "t.json").exists()
