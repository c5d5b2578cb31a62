"""``lcv up``: launch a swarm on this machine and run one lockstep episode, or real time until
Ctrl-C / ``--duration``; write the result and the picture."""

from __future__ import annotations

import json
import signal
import sys
import time
import uuid
from pathlib import Path

import numpy as np

from lcv import inventory, tasks
from lcv.config import controller_from_dict
from lcv.deploy import lab
from lcv.deploy.cli import add_pin_argument
from lcv.deploy.local import LocalSwarm
from lcv.deploy.schedule import load_schedule
from lcv.errors import EpisodeError, UserError
from lcv.extras import require
from lcv.files import human, write_json
from lcv.tasks.base import Trajectory
from lcv.tuner.episodes import batch_episode, result_from_reply
from lcv.tuner.outputs import output_dir
from lcv.wire import SENSING
from lcv.world.cli import add_record_error_argument

#: a lab episode ends once every robot has been at its goal and still this long [s]
LAB_SETTLE_S = 1.0


def cmd_up(args) -> int:
    from lcv.tuner.episodes import write_run

    inv = inventory.load(args.inventory) if args.inventory else None
    if (args.lab_sim or args.deployed) and inv is None:
        flag = "--lab-sim" if args.lab_sim else "--deployed"
        raise UserError(f"{flag} needs a lab inventory: give --inventory LAB.toml")
    task = tasks.task_from_args(args, defaults=inv.scenario if inv else None, defaults_from=inv.source if inv else "")
    controller = tasks.load_task_controller(task, args.params)
    if inv is not None:
        lab.check_inventory(inv, task)
        require(*lab.inventory_needs(inv, args.deployed), what=f"the lab run of {inv.source}")
        args.realtime = True  # robots, or their stand-ins, move in real time
        args.duration = args.duration or task.steps * task.dt_s
        args.rate = args.rate or inv.rate_hz
    rate = args.rate or 1.0 / task.dt_s
    schedule = load_schedule(args.schedule, 1.0 / rate if args.realtime else task.dt_s) if args.schedule else []
    switches = [
        (s.tick, task.check_controller(controller_from_dict(s.table, base=controller, where=s.source), s.source))
        for s in schedule
    ]
    swarm_name = args.swarm or (inv.deploy.swarm if inv and args.deployed else f"{task.name}-{uuid.uuid4().hex[:6]}")
    out = output_dir(args.out, Path("out") / f"up-{swarm_name}", args.force)
    if schedule and args.realtime and args.duration:
        late = [s for s in schedule if s.tick * (1.0 / rate) >= args.duration]
        for s in late:
            print(
                f"warning: the switch at tick {s.tick} ({s.source}) comes after --duration "
                f"{args.duration:g} s and will not happen",
                file=sys.stderr,
            )
    world_args = ["--seed", str(args.seed)]
    if args.realtime:
        world_args += ["--out", str(out)] + (["--duration", str(args.duration)] if args.duration else [])
        if args.rate:
            world_args += ["--rate", str(args.rate)]
        world_args += ["--sensing", args.sensing, "--on-record-error", args.on_record_error]
    agent_args: list[str] = []
    sidecars: list = []
    endpoint = None
    if inv is not None:
        # deployed: the robots hold their copy (lcv deploy install), the world and the lab use the same
        resolved = lab.write_resolved(lab.resolve(inv, args.lab_sim, deployed=args.deployed), out)
        endpoint = lab.world_endpoint(inv, deployed=args.deployed)
        if args.deployed:
            world_args += ["--wait", "300"]
        world_args += ["--inventory", str(resolved), "--until-done", str(LAB_SETTLE_S)]
        agent_args += ["--inventory", str(resolved)]
        if args.lab_sim:
            sidecars.append(
                ("lab", ["lcv.world.lab", "--inventory", str(resolved), "--out", str(out)], out / "lab.ready")
            )
    swarm = LocalSwarm(
        task,
        swarm=swarm_name,
        ids=inv.ids if inv else None,
        params=args.params,
        realtime=args.realtime,
        world_args=tuple(world_args),
        agent_args=tuple(agent_args),
        log_dir=out / "logs",
        verbose=args.verbose,
        secure=not args.insecure,
        sidecars=tuple(sidecars),
        endpoint=endpoint,
        pki_dir=inv.relative(inv.deploy.pki) if inv and args.deployed else None,
        start_agents=not args.deployed,
        pin_agents=args.pin_agents,
    )
    interrupt_on_signals()  # SIGTERM and SIGHUP stop a launch as cleanly as Ctrl-C
    with swarm:
        print(f"swarm name: {swarm.swarm}  (lcv echo --swarm {swarm.swarm}, lcv estop engage --swarm {swarm.swarm})")
        if not args.realtime:
            print(f"running one {args.order} lockstep episode of {task.id} through {len(swarm.ids)} robot processes...")
            reply = swarm.run_episode(order=args.order, seed=args.seed, controller=controller, switches=switches)
            result = result_from_reply(task, controller, reply, args.order, args.seed)
            data = write_run(result, out, switches=[k for k, _ in switches])
        else:
            _send_schedule(swarm, schedule)
            data = _wait_realtime(swarm, args, out)
    _print_summary(data, out)
    if args.realtime and inv is None and data.get("cost") is not None and not switches:
        lockstep = batch_episode(task, controller, seed=args.seed)
        print(
            f"  the same controller and spawn in lockstep (lcv run): cost {lockstep.cost:.3f}. Real time differs: "
            "each robot acts on poses one control period old, its command waits for the world's next tick, and the "
            "robots update in no fixed order (see the docs: robots as processes)"
        )
    if inv is not None:
        ok, lines = lab.verdict(task, inv, data, lab.reference(task, controller), lab.read_lab(out))
        print(f"{task.id} with {', '.join(inv.ids)} ({'lab in a box' if args.lab_sim else inv.source}):")
        print("\n".join(lines))
        data["verdict"] = {"ok": ok, "lines": [line.strip() for line in lines]}
        write_json(out / "result.json", data)
        return 0 if ok else 1
    return 1 if data.get("robots_lost") else 0


def interrupt_on_signals() -> None:
    def interrupt(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupt)
    signal.signal(signal.SIGHUP, interrupt)


def _send_schedule(swarm: LocalSwarm, schedule) -> None:
    """Hand every switch to the robots up front, each to apply at its world tick."""
    from lcv.deploy.params import send_update

    for s in schedule:
        r = send_update(swarm.client, swarm.swarm, s.table, at_tick=s.tick, until="accepted", timeout_s=10)
        if r["rejected"] or r["silent"]:
            raise EpisodeError(
                f"schedule switch at tick {s.tick} ({s.source}): rejected by "
                f"{r['rejected'] or ''} silent {r['silent'] or ''}"
            )
        print(f"  scheduled v{r['version']} at tick {s.tick}: {s.source}")


def _wait_realtime(swarm: LocalSwarm, args, out: Path) -> dict:
    """Wait for the real-time world to finish (duration or Ctrl-C), then draw the picture."""
    from lcv.tuner.pictures import trajectory_png
    from lcv.tuner.report import realtime_title

    world = swarm.procs["world"]
    until = "Ctrl-C" if not args.duration else f"{args.duration:g} s"
    print(f"real time at {args.rate or 1.0 / swarm.task.dt_s:g} Hz until {until}...", flush=True)
    progress = Progress(swarm)
    try:
        while world.poll() is None:
            time.sleep(0.2)
            progress.show()
    except KeyboardInterrupt:
        print("\nstopping: asking the world to write its recording...")
        swarm.kill("world", signal.SIGTERM)
        world.wait(timeout=10)
    swarm.stop()  # the run is over: every process stopped before the picture is drawn
    result_file = out / "result.json"
    if not result_file.exists():
        return _world_died(swarm, out)
    if world.returncode not in (0, -signal.SIGTERM):  # it ended the run itself, and said why
        raise EpisodeError(f"the world ended the run: {_world_said(swarm)} (see {swarm.log_dir / 'world.log'})")
    data = json.loads(result_file.read_text())
    rec = np.load(out / "recording.npz")
    traj = Trajectory(
        task=swarm.task, pos=rec["pos"], vel=rec["vel"], env={k[4:]: rec[k] for k in rec.files if k.startswith("env_")}
    )
    switches = sorted({int(v[0]) for v in rec["versions"] if v[2] > 0}) if len(rec["versions"]) else []
    data["picture"] = str(
        trajectory_png(
            traj,
            out / "trajectory.png",
            realtime_title(swarm.task.id, data["steps"], data["cost"]),
            switches,
            data.get("estops", ()),
        )
    )
    write_json(result_file, data)
    return data


class Progress:
    """What a real-time run is doing, printed as it goes: a line every PERIOD_S seconds (time,
    tick, robots at their goals, late commands), and at once when a robot's commands stop coming
    (held at zero by the world) or come again."""

    PERIOD_S = 2.0
    ASK_S = 0.5  # how often the world is asked

    def __init__(self, swarm: LocalSwarm):
        self.swarm, self.next_line, self.next_ask = swarm, time.monotonic() + self.PERIOD_S, 0.0
        self.stale: set[str] = set()

    def show(self) -> None:
        """Ask the world how it goes (at most every ASK_S) and print what changed."""
        from lcv.deploy.status import world_status

        if time.monotonic() < self.next_ask:
            return
        self.next_ask = time.monotonic() + self.ASK_S
        try:
            st = world_status(self.swarm.client, self.swarm.keys)
        except Exception:  # noqa: BLE001 - the world going away ends the run; the caller sees it
            return
        if st is None or st.tick == 0:
            return
        for rid, row in sorted(st.robots.items()):
            if row.get("held") and rid not in self.stale:
                self.stale.add(rid)
                print(
                    f"  {st.elapsed_s:6.1f} s  {rid}: no command for {row['command_age_s']:.1f} s: "
                    "the world holds it at zero",
                    flush=True,
                )
            elif not row.get("held") and rid in self.stale:
                self.stale.discard(rid)
                print(f"  {st.elapsed_s:6.1f} s  {rid}: commands again", flush=True)
        if time.monotonic() >= self.next_line:
            self.next_line += self.PERIOD_S
            late = sum(r.get("late", 0) for r in st.robots.values()) / max(1, st.tick * len(st.robots))
            goals = [r["at_goal"] for r in st.robots.values() if "at_goal" in r]
            at_goal = f", {sum(goals)}/{len(goals)} at their goals" if goals else ""
            print(
                f"  {st.elapsed_s:6.1f} s  tick {st.tick}{at_goal}, late {100 * late:.1f} %"
                + (f", held at zero: {', '.join(sorted(self.stale))}" if self.stale else "")
                + (", E-STOP" if st.estop else ""),
                flush=True,
            )


def _world_said(swarm: LocalSwarm) -> str:
    """The world process's last word: the one line an lcv process prints when it fails."""
    try:
        lines = (swarm.log_dir / "world.log").read_text(errors="replace").splitlines()
    except OSError:
        return "no log"
    said = [line.split(": ", 1)[1] for line in lines if line.startswith("lcv: ") or line.startswith("lcv world: ")]
    return said[-1] if said else (lines[-1] if lines else "nothing")


def _world_died(swarm: LocalSwarm, out: Path) -> dict:
    """The world ended without a result (killed): report what its streamed recording holds."""
    from lcv.tuner.report import report_recording

    code = swarm.procs["world"].returncode
    recording = out / "recording.mcap"
    if not recording.exists():
        raise EpisodeError(f"the world exited ({code}) before recording anything; see {swarm.log_dir / 'world.log'}")
    rep = report_recording(recording, out)
    raise EpisodeError(
        f"the world exited ({code}) before the end: {rep['ticks']} ticks over {rep['span_s']:g} s "
        f"were recovered from {recording} (picture: {rep['picture']}); "
        f"see {swarm.log_dir / 'world.log'}"
    )


def _print_summary(data: dict, out: Path) -> None:
    cost = "n/a" if data.get("cost") is None else f"{data['cost']:.3f}"
    how = (
        f"real time at {data['rate_hz']:g} Hz"
        if data["engine"] == "realtime"
        else f"lockstep through robot processes, {data['order']} order"
    )
    print(f"{data['task']}: {how}, {data['steps']} ticks, cost {cost}")
    for k, v in data.get("metrics", {}).items():
        print(f"  {k:32s} {human(v)}")
    if "missed_deadline_fraction" in data:
        print(f"  {'missed_deadline_fraction':32s} {data['missed_deadline_fraction']:.4f}")
    rate = data.get("rate_hz") or 1.0
    for rid, n in sorted(data.get("stale_ticks", {}).items()):
        if n:
            print(f"  STALE: {rid} held at zero for {n} ticks ({n / rate:g} s): its commands stopped coming")
    for rid, losses in sorted(data.get("robots_lost", {}).items()):
        back = data.get("robots_rejoined", {}).get(rid, [])
        when = ", ".join(f"{t:g} s (tick {k})" for t, k in losses)
        print(
            f"  ROBOT LOST: {rid} at {when}"
            + (f"; rejoined at {', '.join(f'{t:g} s' for t, _ in back)}" if back else "")
        )
    print(f"wrote {out}/result.json and {data['picture']}")


def register(sub) -> None:
    p = sub.add_parser("up", help="launch the world and one process per robot on this machine")
    p.add_argument("task", help="task name or id")
    tasks.add_scenario_arguments(p)
    p.add_argument(
        "--realtime",
        action="store_true",
        help="real time (poses streamed at a fixed rate) instead of one lockstep episode",
    )
    p.add_argument("--duration", type=float, metavar="S", help="real time: stop after S seconds")
    p.add_argument("--rate", type=float, metavar="HZ", help="real time: world rate (default 1/dt)")
    p.add_argument(
        "--sensing",
        choices=SENSING,
        default="robots",
        help="real time: robots hear each other's poses (default), or the world sends every "
        "pose in one snapshot per tick (motion-capture labs, large simulated swarms)",
    )
    p.add_argument(
        "--order",
        choices=["sequential", "synchronous"],
        default="sequential",
        help="lockstep update order (default sequential)",
    )
    p.add_argument("--params", metavar="FILE.toml", help="params file over the task's preset")
    p.add_argument("--seed", type=int, default=0, help="spawn seed (default 0)")
    p.add_argument("--schedule", metavar="FILE.toml", help="timed parameter switches (see deploy/schedule.py)")
    p.add_argument("--swarm", help="swarm name (default: a fresh unique one, printed)")
    p.add_argument("--out", metavar="DIR", help="output folder (default out/up-<swarm>, a fresh one per run)")
    p.add_argument("--force", action="store_true", help="write into --out even if it holds an earlier run")
    add_record_error_argument(p)
    p.add_argument("-v", "--verbose", action="store_true", help="verbose child logs")
    p.add_argument(
        "--inventory",
        metavar="LAB.toml",
        help="run on the robots of a lab inventory (real time, motion capture, drivers); "
        "see README 'Running on robots'",
    )
    p.add_argument(
        "--lab-sim",
        action="store_true",
        help="with --inventory: play the lab in a box instead of the real robots and mocap",
    )
    p.add_argument(
        "--deployed",
        action="store_true",
        help="with --inventory: the agents run on the robot computers (lcv deploy start); the world "
        "listens on the inventory's world address, with the lab's identities, and waits for them",
    )
    add_pin_argument(p)
    p.add_argument(
        "--insecure",
        action="store_true",
        help="plain TCP and no identities (default: throwaway identities, mutual TLS)",
    )
    p.set_defaults(func=cmd_up, needs=("viz", "record"))  # the picture, the recording
