"""The Zenoh transport shared by the agent, world, tuner and deploy roles.

``lcv`` (the core) stays free of zenoh; this package holds the one place that opens sessions
(``bus``), builds Zenoh configs (``config``) and handles process signals and logging (``process``);
``clock`` puts time behind an object and ``memory`` is an in-process bus for unit tests.
"""

from .bus import Bus, WarnOnce, answers, decode_or_warn
from .clock import Clock, ManualClock, SystemClock
from .config import DEFAULT_ENDPOINT, MODES, ZenohOptions, add_zenoh_arguments, free_endpoint, options_from_args
from .process import StopFlag, instance_id, setup_logging, watch_parent

__all__ = [
    "DEFAULT_ENDPOINT",
    "MODES",
    "Bus",
    "Clock",
    "ManualClock",
    "StopFlag",
    "SystemClock",
    "WarnOnce",
    "ZenohOptions",
    "add_zenoh_arguments",
    "answers",
    "decode_or_warn",
    "free_endpoint",
    "instance_id",
    "options_from_args",
    "setup_logging",
    "watch_parent",
]
