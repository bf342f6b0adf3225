"""Parsers for command-line values (HxW sizes, KEY=VALUE pairs, scalars), and the command-line tools'
one-line error report. Each parser raises :class:`ArgumentValueError`: a ``ValueError`` that argparse,
given the parser as a ``type=``, prints as it is.
"""

from __future__ import annotations

import argparse
import contextlib
import sys


class UserError(Exception):
    """Bad input (a flag, config field, file, dataset or workdir), named in the message; the base of the
    project's own errors. ``train.py``, ``evaluate.py`` and the recorder print it with ``report``."""

    hint = ""  # what to do about it, appended by ``report`` to a message that does not say


def report(e: BaseException) -> int:
    """Prints ``error: <message>[; <hint>]`` as one line on stderr; returns the exit code, 2."""
    msg = " ".join(str(e.args[0] if isinstance(e, KeyError) and e.args else e).split())
    hint = getattr(e, "hint", "")
    print(f"error: {msg}{'; ' + hint if hint and '; ' not in msg else ''}", file=sys.stderr)
    return 2


def absl_flags_parser(argv):
    """``app.run(main, flags_parser=absl_flags_parser)``: a flag or ``--config`` override that does not
    parse (unknown field, wrong type, unknown variant) is reported as one line, exit code 2 (a traceback
    with ``--debug``)."""
    from absl import flags

    try:
        return flags.FLAGS(argv)
    except (flags.Error, AttributeError, KeyError, TypeError, ValueError) as e:
        if "--debug" in argv:
            raise
        msg = e.args[0] if isinstance(e, KeyError) else str(e)
        if isinstance(e, AttributeError):  # ml_collections names only the field
            msg = f"--config: no config field {msg.strip(chr(34))}"
        elif "Traceback" in msg:  # the config file's own error, with its traceback
            msg = "--config: " + msg.strip().splitlines()[-1].split(": ", 1)[-1]
        sys.exit(report(UserError(f"{msg}; see --helpfull for the flags, configs/common.py for the config fields")))


class ArgumentValueError(UserError, ValueError, argparse.ArgumentTypeError):
    """A command-line value that does not parse; the message names it and says what was expected."""


def parse_hw(text: str, name: str = "image size", minimum: int = 1) -> tuple[int, int]:
    """'480x640' -> (480, 640): a height and width of at least ``minimum`` each. ``name`` (e.g. the
    flag) starts the error message."""
    what = f"{name} {text!r}" if name else repr(text)
    try:
        h, w = (int(v) for v in str(text).strip().lower().split("x"))
    except ValueError:
        raise ArgumentValueError(f"{what}: expected HxW, e.g. 480x640") from None
    if h < minimum or w < minimum:
        raise ArgumentValueError(f"{what}: height and width must be at least {minimum}")
    return h, w


def parse_hw_list(text: str, name: str = "image size", minimum: int = 1) -> list[tuple[int, int]]:
    """'120x160,480x640' -> [(120, 160), (480, 640)]."""
    return [parse_hw(item, name, minimum) for item in str(text).split(",")]


def hw_type(minimum: int = 1):
    """An argparse ``type=`` for one HxW (argparse names the flag in its message)."""
    return lambda text: parse_hw(text, "", minimum)


def hw_list_type(minimum: int = 1):
    """An argparse ``type=`` for comma-separated HxW sizes."""
    return lambda text: parse_hw_list(text, "", minimum)


def parse_pairs(items, name: str) -> dict[str, str]:
    """["a=1", "b=x=y"] -> {"a": "1", "b": "x=y"}: KEY=VALUE items (repeated keys: the last wins)."""
    out = {}
    for item in items:
        key, sep, value = str(item).partition("=")
        if not sep or not key:
            raise ArgumentValueError(f"{name} {item!r}: expected KEY=VALUE")
        out[key] = value
    return out


def parse_value(text: str):
    """A KEY=VALUE value: true/false -> bool, then int, then float, else the text itself."""
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    for cast in (int, float):
        with contextlib.suppress(ValueError):  # not this type: try the next
            return cast(text)
    return text
