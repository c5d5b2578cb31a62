"""Every number on a command line, checked before any work starts (one line, exit code 2).

argparse converts ``--seed -1`` or ``--rate nan`` without complaint; ``check_numbers`` applies one
rule per option name, whichever command it belongs to, so a new command inherits the checks.
``HelpFormatter`` is argparse's, for the processes that run on robots (see its docstring).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable

from .errors import LcvError, UserError

Rule = tuple[Callable[[float], bool], str]
POSITIVE: Rule = (lambda v: v > 0, "must be greater than 0")
AT_LEAST_1: Rule = (lambda v: v >= 1, "must be at least 1")
NON_NEGATIVE: Rule = (lambda v: v >= 0, "must be 0 or more")
ANY: Rule = (lambda v: True, "")

#: argparse dest -> rule. Options not listed need only be finite.
RULES: dict[str, Rule] = {
    "seed": NON_NEGATIVE,
    "episode_seed": NON_NEGATIVE,
    "at_tick": NON_NEGATIVE,
    "group": ANY,
    "steps": AT_LEAST_1,
    "calls": AT_LEAST_1,
    "trials": AT_LEAST_1,
    "episodes": AT_LEAST_1,
    "initial": AT_LEAST_1,
    "seeds": AT_LEAST_1,
    "repeat": AT_LEAST_1,
    "count": AT_LEAST_1,
    "mc_trials": NON_NEGATIVE,
    "report_mc_trials": NON_NEGATIVE,
    "rate": POSITIVE,
    "duration": POSITIVE,
    "stale": POSITIVE,
    "max_speed": POSITIVE,
    "max_accel": POSITIVE,
    "geofence": POSITIVE,
    "mocap_timeout": POSITIVE,
    "max_abs_param": POSITIVE,
    "cmd_timeout": POSITIVE,
    "tick_timeout": POSITIVE,
    "timeout": POSITIVE,
    "wait": NON_NEGATIVE,
    "at_time": NON_NEGATIVE,
    "seconds": POSITIVE,
    "days": AT_LEAST_1,
    "watch": POSITIVE,
    "until_done": POSITIVE,
    "wait_for_world": NON_NEGATIVE,
    "lines": AT_LEAST_1,
    "speed": POSITIVE,
}
#: options where "inf" means "for ever"
UNBOUNDED = {"wait_for_world"}


def check_numbers(args) -> None:
    """A UserError naming the option for the first number that breaks its rule or is not finite."""
    for dest, value in sorted(vars(args).items()):
        values = value if isinstance(value, (list, tuple)) else [value]
        for v in values:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                continue
            flag = "--" + dest.replace("_", "-")
            if not math.isfinite(v) and not (dest in UNBOUNDED and v == math.inf):
                raise UserError(f"{flag} {v}: must be a finite number")
            ok, why = RULES.get(dest, ANY)
            if not ok(v):
                raise UserError(f"{flag} {v:g}: {why}")


def terminal_columns() -> int:
    """``shutil.get_terminal_size().columns``: $COLUMNS if a positive number, else the width of
    the terminal on standard output, else 80."""
    try:
        columns = int(os.environ.get("COLUMNS", "0"))
    except ValueError:
        columns = 0
    if columns <= 0:
        out = sys.__stdout__  # None without a standard output
        try:
            columns = os.get_terminal_size(out.fileno()).columns if out is not None else 0
        except (ValueError, OSError):  # not a terminal, or closed
            columns = 0
    return columns if columns > 0 else 80


class HelpFormatter(argparse.HelpFormatter):
    """argparse's help formatter, told the terminal's width. argparse asks shutil for it, on every
    ``add_argument``, and shutil loads zlib, bz2 and lzma with it: about 0.6 MB of an agent's memory for
    one number (``bench/bench_memory.py``)."""

    def __init__(
        self, prog: str, indent_increment: int = 2, max_help_position: int = 24, width: int | None = None
    ) -> None:
        super().__init__(
            prog, indent_increment, max_help_position, terminal_columns() - 2 if width is None else width
        )  # argparse's own margin


def exit_code(func, args, prog: str = "lcv") -> int:
    """Run a command function; user errors are one line on stderr and exit code 2, other
    deliberate errors exit code 1, Ctrl-C 130. Never a traceback for user error.

    Before the function: every number is checked (``check_numbers``) and the extras the command
    needs are installed (``args.needs``: extra names, or a function of args giving them)."""
    try:
        check_numbers(args)
        needs = getattr(args, "needs", ())
        if needs:
            from .extras import require

            what = f"{prog} {getattr(args, 'command', '')}".strip()
            require(*(needs(args) if callable(needs) else needs), what=what)
        return int(func(args) or 0)
    except UserError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except LcvError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # the reader went away (| head): nothing more to say
        return 0
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
