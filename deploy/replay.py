"""``lcv replay FILE.mcap``: play a recording back onto a wire of its own, at its pace or faster.

The replay is a router (like a world) on a loopback port of its own, registered as a swarm of this
machine (``<name>-replay`` by default), so ``lcv view --swarm NAME``, ``lcv echo`` or
``lcv record`` join it as they would join the live swarm. An ``lcv record`` file is played as it
was on the wire, every key moved under the replay's swarm; a run's recording (the world's ticks)
is played as the world's pose stream and episode announcements. It sends only what the file holds
and answers nothing: no robot can be commanded through it, and robots never connect to it (they
connect to their world).
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

from lcv import wire
from lcv.errors import UserError
from lcv.keys import Keys, check_name
from lcv.transport import Bus, StopFlag, ZenohOptions, free_endpoint, setup_logging
from lcv.transport.trust import register_swarm, unregister_swarm

log = logging.getLogger("lcv.replay")


def wire_messages(path: Path) -> tuple[list[tuple[str, bytes, int]], dict]:
    """(topic, payload, log time [ns]) in log-time order, and the file's metadata by name."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            messages = [(ch.topic, msg.data, msg.log_time) for _, ch, msg in reader.iter_messages(log_time_order=True)]
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
    except OSError as e:
        raise UserError(f"{path}: cannot read ({e.strerror or e})") from None
    except Exception as e:  # a torn file: replay what the stream reader recovers
        from lcv.world.recording import read

        log.warning("%s: %s; replaying the ticks recovered from it", path, e)
        rec = read(path)
        return ticks_as_wire(rec), {"lcv.run": rec.metadata}
    return messages, meta


def ticks_as_wire(rec) -> list[tuple[str, bytes, int]]:
    """A run's recording as the world would have sent it: poses per tick, an episode each second."""
    from lcv import tasks

    meta = rec.metadata
    ids = list(meta.get("ids") or [f"r{i}" for i in range(rec.pos.shape[1])])
    task = tasks.make(meta["task"], meta.get("scenario") or None)
    rate = float(meta.get("rate_hz") or 1.0 / task.dt_s)
    keys = Keys(recorded_swarm(rec))
    groups = task.group_ids
    episode = wire.encode(
        wire.Episode(
            episode="replay",
            task=task.id,
            order="realtime",
            steps=-1,
            ids=tuple(ids),
            controller=None,
            version=0,
            realtime=True,
            rate_hz=rate,
            scenario=task.scenario.to_json(),
        )
    )
    yaw = rec.yaw if rec.yaw is not None else None
    out = []
    for k in range(len(rec.tick)):
        t_ns = int(round(k / rate * 1e9))
        if k % max(1, int(rate)) == 0:
            out.append((keys.episode, episode, t_ns))
        for i, rid in enumerate(ids):
            pose = wire.Pose(
                id=rid,
                stamp=float(rec.tick[k]),
                pos=(float(rec.pos[k][i][0]), float(rec.pos[k][i][1])),
                vel=(float(rec.vel[k][i][0]), float(rec.vel[k][i][1])),
                group=groups[i],
                yaw=0.0 if yaw is None else float(yaw[k][i]),
            )
            out.append((keys.world_pose(rid), wire.encode(pose), t_ns))
    return out


def recorded_swarm(rec) -> str:
    """The name of the swarm a run's recording was made of (its task's name when it says none)."""
    from lcv import tasks

    name = rec.metadata.get("swarm") or tasks.definition(rec.metadata["task"]).name
    return check_name(str(name), "recorded swarm")


def plan(path: Path) -> tuple[list[tuple[str, bytes, int]], str]:
    """What to send ((key under lcv/<orig>/..., payload, log time)) and the recorded swarm's name."""
    messages, meta = wire_messages(path)
    run = meta.get("lcv.run", {})
    on_wire = [m for m in messages if m[0].startswith("lcv/")]
    if on_wire:
        return on_wire, str(run.get("swarm") or on_wire[0][0].split("/")[1])
    from lcv.world.recording import read

    rec = read(path)
    if len(rec.tick) == 0 or "task" not in rec.metadata:
        raise UserError(f"{path}: neither an lcv record file nor a run's recording")
    return ticks_as_wire(rec), recorded_swarm(rec)


def cmd_replay(args) -> int:
    path = Path(args.file)
    messages, recorded = plan(path)
    name = check_name(args.swarm or f"{recorded}-replay", "swarm")
    setup_logging("replay", args.verbose)
    stop = StopFlag().install()
    endpoint = args.listen or free_endpoint()
    if not endpoint.startswith("tcp/127.0.0.1:"):
        log.warning("replaying on %s: anyone who reaches it sees the recorded traffic", endpoint)
    old, new = f"lcv/{recorded}/", f"{Keys(name).prefix}/"
    with Bus(ZenohOptions(mode="router", listen=(endpoint,))) as bus:
        registry = register_swarm(name, endpoint, None, os.getpid())
        try:
            print(
                f"replaying {path} ({len(messages)} messages) as swarm {name} on {endpoint} at x{args.speed:g} "
                f"(lcv view --swarm {name}) ...",
                flush=True,
            )
            if args.wait:
                stop.wait(args.wait)  # time for viewers to join before the first message
            sent = replay(bus, messages, old, new, args.speed, stop)
        finally:
            unregister_swarm(registry)
    print(f"replayed {sent} of {len(messages)} messages")
    return 0


def replay(bus: Bus, messages, old: str, new: str, speed: float, stop: StopFlag) -> int:
    """Send every message at its recorded offset / speed; the number sent (fewer if stopped)."""
    if not messages:
        return 0
    t0_rec, t0 = messages[0][2], time.monotonic()
    for n, (key, payload, t_ns) in enumerate(messages):
        due = t0 + (t_ns - t0_rec) / 1e9 / speed
        delay = due - time.monotonic()
        if delay > 0 and stop.wait(delay):
            return n
        if stop.is_set():
            return n
        bus.put(new + key[len(old) :] if key.startswith(old) else key, payload, reliable=True)
    return len(messages)


def register(sub) -> None:
    p = sub.add_parser("replay", help="play a recording back onto a wire of its own (for lcv view, echo, record)")
    p.add_argument("file", metavar="FILE.mcap", help="an lcv record file or a run's recording.mcap")
    p.add_argument("--speed", type=float, default=1.0, help="play this many times faster (default 1)")
    p.add_argument("--swarm", help="the replay's swarm name (default <recorded>-replay)")
    p.add_argument("--listen", metavar="ENDPOINT", help="where (default a free port on 127.0.0.1)")
    p.add_argument("--wait", type=float, default=0.0, metavar="S", help="wait S seconds before the first message")
    p.add_argument("-v", "--verbose", action="store_true")
    p.set_defaults(func=cmd_replay, needs=("record",))
