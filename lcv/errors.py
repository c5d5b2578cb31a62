"""One exception tree. Every error a user can cause is a ``UserError`` with a message that names
the file, key, robot or name at fault and says how to fix it; the CLI prints it on one line and
exits with code 2."""

from __future__ import annotations

from collections.abc import Iterable


class LcvError(Exception):
    """Base of every error raised on purpose by lcv-swarm."""


class UserError(LcvError):
    """Bad input from a person: a config file, a CLI argument, a name. Exit code 2."""


class ConfigError(UserError):
    """A malformed or inconsistent configuration (TOML file, controller, params)."""


class UnknownNameError(ConfigError):
    """A name (task, measurement, key, optimizer) that does not exist."""


class WireError(LcvError):
    """A message that could not be decoded: names the key and the field."""


class TransportError(LcvError):
    """A Zenoh session could not be opened (an endpoint in use, unreachable, a TLS failure)."""


class EpisodeError(LcvError):
    """An episode could not complete: a robot missing, dead or silent. Names the robot id."""


def did_you_mean(name: str, choices: Iterable[str]) -> str:
    """`` (did you mean 'x'?)`` for the closest choice, or the list of choices when none is close."""
    choices = sorted(set(choices))
    import difflib  # only when a name is wrong

    close = difflib.get_close_matches(name, choices, n=1, cutoff=0.7)  # 0.6 took 'bayes' for 'cmaes'
    if close:
        return f" (did you mean '{close[0]}'?)"
    return f" (choices: {', '.join(choices)})" if choices else ""


def unknown(kind: str, name: str, choices: Iterable[str], where: str = "") -> UnknownNameError:
    """Build the standard 'unknown <kind>' error with a suggestion."""
    prefix = f"{where}: " if where else ""
    return UnknownNameError(f"{prefix}unknown {kind} '{name}'{did_you_mean(name, choices)}")
