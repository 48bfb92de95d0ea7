"""An interrupt that Python drops inside a callback is raised at the next progress step."""

import gc
import signal

import pytest

from fivebar_jax import interrupts
from fivebar_jax.cli import main as cli
from fivebar_jax.progress import progress


def _signal_inside_a_gc_callback(signum):
    """Deliver the handler's exception where Python only reports it (as XLA's gc callback
    did when a SIGTERM came mid-collection)."""

    def callback(phase, info):
        if phase == "start":
            interrupts.on_signal(signum, None)

    gc.callbacks.append(callback)
    try:
        gc.collect()  # "Exception ignored in: ...": the interrupt does not propagate here
    finally:
        gc.callbacks.remove(callback)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("drawn", [False, True])
def test_dropped_interrupt_is_raised_at_the_next_progress_step(drawn, monkeypatch):
    """Quiet bars (stderr not a terminal) and drawn ones (their update) alike."""
    monkeypatch.setenv("FIVEBAR_PROGRESS", "1" if drawn else "0")
    interrupts.clear()
    _signal_inside_a_gc_callback(signal.SIGTERM)
    steps = []
    with pytest.raises(interrupts.Interrupted) as exc:
        for i in progress(range(5)):
            steps.append(i)
    assert exc.value.signum == signal.SIGTERM and steps == [0]
    interrupts.clear()
    assert list(progress(range(3))) == [0, 1, 2]  # handled: not again


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_interrupt_dropped_after_the_last_progress_step_still_ends_the_command(
        tmp_path, capsys, monkeypatch):
    """A SIGTERM lost in a gc callback while ``fivebar simulate`` writes its summary (after its
    last progress step): the command ends as interrupted, exit 143, and leaves no output."""
    from fivebar_jax.io import summary_json

    real = summary_json.write_summary

    def write_summary(*a, **kw):
        _signal_inside_a_gc_callback(signal.SIGTERM)
        return real(*a, **kw)

    monkeypatch.setattr(summary_json, "write_summary", write_summary)
    out = tmp_path / "run"
    assert cli.main(["simulate", "--out", str(out), "--duration", "0.05",
                     "--substeps", "1"]) == 143
    assert capsys.readouterr().err.strip().splitlines()[-1] == \
        "fivebar simulate: interrupted (SIGTERM)"
    assert list(tmp_path.iterdir()) == []
