"""The Zenoh transport shared by the agent, world, tuner and deploy roles.

``lcv`` (the core) stays free of zenoh; this package holds the one place that opens sessions,
builds Zenoh configs and turns callbacks into latest-only or queued hand-offs.
"""
