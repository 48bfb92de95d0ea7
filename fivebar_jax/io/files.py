"""Reading the user's input files safely, and the strict JSON types every reader checks.

One place for both, so every command words a problem the same way:

- ``read_input_bytes`` / ``open_input_text``: a path named on a command line must be a regular
  file. It is opened without blocking (a FIFO would otherwise block forever) and refused when
  it is a folder, a FIFO, a device or a socket: ``PATH: is a folder, not a regular file``.
- ``load_json_input``: the above plus JSON parsing.
- ``json_bool``, ``json_number``, ``json_int``, ``json_numbers``, ``json_signs``: strict JSON
  types. A boolean must be JSON ``true``/``false`` (the string "false" is not a boolean), a
  number must not be a boolean (Python's ``bool`` is an ``int``), an integer must be integral,
  a sign exactly +1 or -1, and NaN or Infinity (which Python's json reads) is no number. Each raises ``error(f"{where}: expected {what}, got {value}")``.
"""

from __future__ import annotations

import io
import json
import math
import os
import stat


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    return "not a regular file"


def open_input_fd(path, error=ValueError) -> int:
    """A read-only file descriptor of the regular file ``path`` (the caller closes it);
    ``error`` with the reason when it is missing, unreadable or not a regular file."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except FileNotFoundError:
        raise error(f"{path}: no such file") from None
    except OSError as exc:
        raise error(f"{path}: {exc.strerror.lower() if exc.strerror else exc}") from None
    try:
        mode = os.fstat(fd).st_mode
    except OSError as exc:
        os.close(fd)
        raise error(f"{path}: {exc.strerror}") from None
    if not stat.S_ISREG(mode):
        os.close(fd)
        raise error(f"{path}: is {_kind(mode)}, not a regular file")
    os.set_blocking(fd, True)
    return fd


def read_input_bytes(path, error=ValueError) -> bytes:
    """The bytes of the regular file ``path`` (``open_input_fd``'s checks)."""
    with os.fdopen(open_input_fd(path, error), "rb") as f:
        try:
            return f.read()
        except OSError as exc:
            raise error(f"{path}: {exc.strerror}") from None


def open_input_text(path, error=ValueError, newline=None) -> io.TextIOBase:
    """The regular file ``path`` opened as UTF-8 text for streaming (``open_input_fd``'s
    checks); use it as a context manager."""
    return open(open_input_fd(path, error), "r", encoding="utf-8", newline=newline)


def parse_json(raw: bytes, where, error=ValueError):
    """``raw`` parsed as JSON; ``error`` naming ``where`` when malformed or not UTF-8."""
    try:
        return json.loads(raw)  # NaN / Infinity parse; the typed readers refuse them by name
    except json.JSONDecodeError as exc:
        raise error(f"{where}: malformed JSON: {exc.msg} at line {exc.lineno} "
                    f"column {exc.colno}") from None
    except UnicodeDecodeError as exc:
        raise error(f"{where}: not UTF-8 text ({exc.reason})") from None


def load_json_input(path, error=ValueError):
    """(the parsed JSON, the file's bytes) of the regular file ``path``."""
    raw = read_input_bytes(path, error)
    return parse_json(raw, path, error), raw


def _show(v) -> str:
    try:
        return json.dumps(v)
    except (TypeError, ValueError):
        return repr(v)


def _fail(error, where, what, v):
    raise error(f"{where}: expected {what}, got {_show(v)}")


def is_number(v) -> bool:
    """A JSON number: int or float, not a bool, finite (an integer past float's range is
    not)."""
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def json_bool(where, v, error=ValueError) -> bool:
    if not isinstance(v, bool):
        _fail(error, where, "true or false", v)
    return v


def json_number(where, v, error=ValueError, allow_none=False):
    if allow_none and v is None:
        return None
    if not is_number(v):
        _fail(error, where, "a number" + (" or null" if allow_none else ""), v)
    return float(v)


def json_int(where, v, error=ValueError) -> int:
    if not (isinstance(v, int) and not isinstance(v, bool)):
        if not (isinstance(v, float) and v.is_integer()):
            _fail(error, where, "an integer", v)
    return int(v)


def json_numbers(where, v, error=ValueError, length=None):
    """A number or a list of numbers (``length`` of them when given) as a float or a list of
    floats; nested lists are refused."""
    if isinstance(v, list):
        if not v or not all(is_number(x) for x in v) or (length is not None
                                                         and len(v) != length):
            n = f"{length} " if length is not None else ""
            _fail(error, where, f"a list of {n}numbers", v)
        return [float(x) for x in v]
    if length is not None:
        _fail(error, where, f"a list of {length} numbers", v)
    if not is_number(v):
        _fail(error, where, "a number or a list of numbers", v)
    return float(v)


def json_signs(where, v, length, error=ValueError) -> tuple:
    """A list of ``length`` signs, each exactly 1 or -1, as a tuple of ints."""
    if not (isinstance(v, list) and len(v) == length
            and all(is_number(x) and float(x) in (1.0, -1.0) for x in v)):
        _fail(error, where, f"a list of {length} signs (1 or -1)", v)
    return tuple(int(x) for x in v)


def json_sign(where, v, error=ValueError) -> int:
    if not (is_number(v) and float(v) in (1.0, -1.0)):
        _fail(error, where, "1 or -1", v)
    return int(v)
