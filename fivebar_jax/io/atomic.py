"""Atomic file writes: a temporary file in the target folder, then os.replace."""

import json
import os
import tempfile

from fivebar_jax.io.outputs import final_path, final_paths


def write_json_atomic(path, obj) -> None:
    """json.dump to a temporary file in the same folder, then os.replace: never half-written.
    The paths it records are final ones: while a command's outputs are staged, every string
    goes through ``outputs.final_path`` (a summary names its figures where they will be)."""
    write_text_atomic(path, json.dumps(final_paths(obj), indent=2, sort_keys=False) + "\n")


def write_text_atomic(path, text: str) -> None:
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=os.path.basename(str(path)))
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def record_final_paths(path) -> None:
    """Rewrite the text file ``path`` (one a program outside Python wrote, e.g. the C
    runtime's log naming its gain file) with ``outputs.final_path`` applied to its text, so it
    names the final paths; unchanged files are left as they are."""
    with open(path) as f:
        text = f.read()
    final = final_path(text)
    if final != text:
        write_text_atomic(path, final)
