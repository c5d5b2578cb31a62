"""The lean single-robot law (lcv.lean) gives bitwise the batch engine's rows; lcv.exact's
arithmetic is the same for floats and arrays, and close to the C library's."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from lcv import cliargs, exact, kernel, lean, measures, tasks
from lcv.controller import Controller, ScalarSpec, VectorSpec
from lcv.deploy.local import LocalSwarm
from lcv.deploy.status import world_status
from lcv.errors import ConfigError
from lcv.tasks.conformance import lean_mismatches, lean_view
from lcv.world.batch import spawns

TASKS = ["antipodal", "antipodal-lab", "cohesion", "flocking", "foraging", "pattern"]
POWERS = (-3.0, -2.0, -1.5, -1.0, -0.5, 0.5, 1.0, 2.0, 2.5, 3.0, 6.0)


def _small(name: str) -> tasks.Task:
    """The task with few robots (the batch engine's rows are the same for any count)."""
    t = tasks.get(name)
    return t if t.n_robots <= 7 else tasks.definition(name).make({"robots": 7})


def random_states(task: tasks.Task, rng: np.random.Generator, B: int = 6):
    """B rows near the task's spawn, moved and shuffled so neighbours come and go; velocities
    random, some robots at rest. pos, vel (B, N, 2), env or None."""
    pos, vel = spawns(task, rng.integers(0, 1000, B))
    R = task.sensing.range_m
    pos = pos * rng.uniform(0.05, 1.0, (B, 1, 1)) + rng.normal(0.0, 0.3 * R, pos.shape)
    vel = rng.normal(0.0, task.max_speed_mps, vel.shape) * (rng.random(vel.shape[:2]) < 0.8)[..., None]
    env = None
    if task.environment is not None:
        env = task.environment.initial((B,))
        env = {k: rng.integers(0, 201, v.shape).astype(float) for k, v in env.items()}
    return pos, vel, env


def degenerate_states(task: tasks.Task) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(label, pos (1, N, 2), vel (1, N, 2)) for the cases a law must define."""
    N, R = task.n_robots, task.sensing.range_m
    zeros = np.zeros((1, N, 2))
    ring = np.stack([np.cos(np.arange(N) * 2 * np.pi / N), np.sin(np.arange(N) * 2 * np.pi / N)], -1)[None]
    line = np.stack([np.arange(N) * R, np.zeros(N)], -1)[None]  # neighbours exactly at the range
    # robot 0 at the origin, the others a hair inside the range along x (alternating sides) and
    # ever further off the axis: some sensed, some (|dx| < range, distance >= range) not
    k = np.arange(N)
    just_inside = np.stack(
        [np.where(k == 0, 0.0, np.nextafter(R, 0.0) * np.where(k % 2, 1.0, -1.0)), k * 1e-8 * R], -1
    )[None]
    out = [
        ("all at the origin", zeros, zeros),
        ("all at one point", zeros + 3.25, zeros + 0.5),
        ("alone: others beyond range", line * 1.5, zeros),
        ("exactly at the range", line, zeros),
        ("equal distances (ties)", ring * (R / 4), -ring),
        ("negative zeros", -zeros, -zeros),
        ("far away", zeros + 1e6 + line, zeros),
        ("tiny separations", line * 1e-9, zeros),
        # one axis a hair inside the range, the other nearly zero: the range rule's own cases
        # behind the scan's |dx| < range shortcut
        ("just inside the range", just_inside, zeros),
        ("just inside, leftwards", -just_inside, zeros),
    ]
    if task.goals is not None:
        out.append(("everyone at the goal", task.goals[None].copy(), zeros))
    return out


def random_controller(task: tasks.Task, rng: np.random.Generator) -> Controller:
    """Every measurement the task provides, as scalars with random transforms (products too)
    and as vectors (some turned), a random P, gain and speed rule."""
    sc, vc = task.measurements()
    scalars = []
    for k, name in enumerate(sc):
        of = (name,) if rng.random() < 0.7 else (name, str(rng.choice(sc)))
        scalars.append(
            ScalarSpec(
                name=f"s{k}",
                of=of,
                gain=float(rng.choice([1.0, rng.normal(0, 3)])),
                scale=float(rng.choice([1.0, rng.uniform(0.01, 2)])),
                power=float(rng.choice(POWERS)),
            )
        )
    vectors = [VectorSpec(name=f"v{j}", of=name, perp=bool(rng.random() < 0.4)) for j, name in enumerate(vc)]
    P = rng.normal(0, 1, (len(vectors), len(scalars))) * (rng.random((len(vectors), len(scalars))) < 0.6)
    return Controller(
        scalars=tuple(scalars),
        vectors=tuple(vectors),
        P=P,
        gain=float(rng.choice([1.0, 10.0])),
        speed_rule=str(rng.choice(["clip", "renormalise"])),  # type: ignore[arg-type]
        max_speed_mps=task.max_speed_mps,
    )


@pytest.mark.parametrize("name", TASKS)
def test_lean_law_is_the_batch_row_for_presets_and_random_controllers(name):
    task = _small(name)
    rng = np.random.default_rng(abs(hash(name)) % 2**32)
    for trial in range(8):
        pos, vel, env = random_states(task, rng)
        controller = task.preset if trial == 0 else random_controller(task, rng)
        assert lean_mismatches(task, controller, pos, vel, env) == [], f"trial {trial}"


@pytest.mark.parametrize("name", TASKS)
def test_the_generated_command_is_the_reference_loop_bit_for_bit(name):
    """Law.command is generated per controller (the loop unrolled); the conformance tests above
    hold it to the batch engine, this one to the loop it is generated from."""
    task = _small(name)
    rng = np.random.default_rng(11)
    for trial in range(6):
        pos, vel, env = random_states(task, rng, B=2)
        c = task.preset if trial == 0 else random_controller(task, rng)
        law = lean.Law.of(c, task.goal_tolerance_m)
        assert law.command is not law.reference_command  # the generated one is what a robot runs
        for b in range(2):
            for i in range(task.n_robots):
                view = lean_view(task, b, i, pos, vel, env)
                got, want = np.array(law.command(view)), np.array(law.reference_command(view))
                assert got.tobytes() == want.tobytes(), (trial, b, i, got, want)


def degenerate_cases(task: tasks.Task, random_controllers: int):
    """(label, controller, pos, vel, env) for every degenerate state with the preset and some
    random controllers; for a task with search points, also counters at zero (the weighted
    centroid vanishes)."""
    rng = np.random.default_rng(7)
    controllers = [task.preset] + [random_controller(task, rng) for _ in range(random_controllers)]
    env = None if task.environment is None else task.environment.initial((1,))
    for label, pos, vel in degenerate_states(task):
        for c in controllers:
            yield label, c, pos, vel, env
    if env is not None:
        pos, vel, _ = random_states(task, rng, B=1)
        yield "counters at zero", controllers[1], pos, vel, {k: 0 * v for k, v in env.items()}


@pytest.mark.parametrize("name", TASKS)
def test_lean_law_is_the_batch_row_in_degenerate_states(name):
    task = _small(name)
    for label, c, pos, vel, env in degenerate_cases(task, 3):
        assert lean_mismatches(task, c, pos, vel, env) == [], label


def test_both_paths_know_the_same_measurements():
    assert set(lean.SCALARS) == set(measures.SCALARS)
    assert set(lean.VECTORS) == set(measures.VECTORS)
    # what a measurement needs is declared once, in lcv.lean, for measurements that exist
    assert set(lean.NEEDS) <= set(lean.SCALARS) | set(lean.VECTORS)
    assert set(lean.NEEDS.values()) == {"goal", "search_points"}


def _task_for(name: str) -> tasks.Task:
    need = measures.NEEDS.get(name)
    if need == "goal":
        return _small("antipodal")
    return _small("foraging" if need == "search_points" else "cohesion")


def _nudged(fn, vector: bool):
    if vector:
        return lambda m: tuple(np.add(fn(m), np.full(2, 1e-9)) * 1.0)
    return lambda m: fn(m) + 1e-9


@pytest.mark.parametrize("path", ["lean", "batch"])
@pytest.mark.parametrize("name", sorted({*measures.SCALARS, *measures.VECTORS}))
def test_a_measure_changed_in_one_path_only_is_caught(monkeypatch, path, name):
    """Nudge one measurement in one path by 1e-9: the conformance check names it."""
    task = _task_for(name)
    registry = (
        (lean if path == "lean" else measures).SCALARS
        if name in measures.SCALARS
        else (lean if path == "lean" else measures).VECTORS
    )
    vector = name in measures.VECTORS
    if path == "batch" and vector:
        fn = registry[name]
        monkeypatch.setitem(registry, name, lambda m: fn(m) + 1e-9)
    else:
        monkeypatch.setitem(registry, name, _nudged(registry[name], vector))
    pos, vel, env = random_states(task, np.random.default_rng(3), B=2)
    found = lean_mismatches(task, task.preset, pos, vel, env, limit=10_000)
    assert any(f"measure {name}:" in line for line in found), found[:3]


def test_a_changed_transform_or_speed_rule_is_caught(monkeypatch):
    task = _small("flocking")
    pos, vel, env = random_states(task, np.random.default_rng(4), B=2)
    monkeypatch.setattr(lean, "power", lambda x, p, sqrt=exact.sqrt_float: exact.power(x, p, sqrt) * (1 + 2**-50))
    assert any("scalar repulsion" in line for line in lean_mismatches(task, task.preset, pos, vel, env))
    monkeypatch.undo()
    of = lean.Law.of
    monkeypatch.setattr(
        lean.Law,
        "of",
        classmethod(lambda cls, c, tol=None: replace(of(c, tol), max_speed_mps=c.max_speed_mps * (1 + 2**-50))),
    )
    fast = Controller(
        scalars=task.preset.scalars,
        vectors=task.preset.vectors,
        P=np.asarray(task.preset.P) * 50,
        max_speed_mps=task.max_speed_mps,
    )
    found = lean_mismatches(task, fast, pos, vel, env)
    assert found and all("command" in line for line in found)


# --- lcv.exact ------------------------------------------------------------------------------------
SPECIAL = [0.0, -0.0, math.inf, -math.inf, math.nan, 1.0, -1.0, 1e-300, -5e-324, 0.4375, 2.4375, 2.0**66]


def test_atan2_is_the_same_for_floats_and_arrays_and_within_an_ulp_of_libm():
    rng = np.random.default_rng(0)
    y = np.concatenate([rng.uniform(-20, 20, 20000), rng.normal(0, 1e-8, 500), rng.uniform(-1e10, 1e10, 500)])
    x = np.concatenate([rng.uniform(-20, 20, 20000), rng.uniform(-1, 1, 500), rng.uniform(-1e-3, 1e-3, 500)])
    sy, sx = np.meshgrid(SPECIAL, SPECIAL)
    y, x = np.concatenate([y, sy.ravel()]), np.concatenate([x, sx.ravel()])
    arr = exact.atan2_array(y, x)
    flt = np.array([exact.atan2_float(a, b) for a, b in zip(y.tolist(), x.tolist())])
    nan = np.isnan(arr)
    assert np.array_equal(nan, np.isnan(flt))
    assert np.array_equal(arr[~nan].view(np.int64), flt[~nan].view(np.int64))  # signed zeros too
    small = exact.FLOATS_UP_TO  # small arrays go element by element: the same bits as large ones
    pieces = np.concatenate([exact.atan2_array(y[i : i + small], x[i : i + small]) for i in range(0, len(y), small)])
    assert len(y) > small and np.array_equal(np.isnan(pieces), nan)
    assert np.array_equal(pieces[~nan].view(np.int64), arr[~nan].view(np.int64))
    assert exact.atan2_array(y[:6].reshape(2, 3), 1.0).shape == (2, 3)  # broadcast, shaped as numpy's
    ref = np.array([math.atan2(a, b) for a, b in zip(y.tolist(), x.tolist())])
    assert np.array_equal(np.isnan(ref), nan)
    assert np.all(np.abs(arr[~nan] - ref[~nan]) <= np.spacing(np.abs(ref[~nan])))
    edge = [0.0, -0.0, math.inf, -math.inf, math.nan, 1.0, -1.0]  # fdlibm's special cases are libm's
    for a in edge:
        for b in edge:
            want, got = math.atan2(a, b), exact.atan2_float(a, b)
            assert (want != want and got != got) or (want == got and math.copysign(1, want) == math.copysign(1, got))


@pytest.mark.parametrize("p", POWERS + (-16.0, 16.0, 4.0))
def test_powers_are_products_the_same_for_floats_and_arrays(p):
    x = np.concatenate([np.random.default_rng(1).uniform(1e-6, 30, 5000), [0.0, 1.0, math.inf, math.nan]])
    with np.errstate(divide="ignore"):  # 0 ** negative is inf, as numpy's
        arr = exact.power(x, p, np.sqrt)
    flt = np.array([math.inf if (v == 0 and p < 0) else exact.power(v, p) for v in x.tolist()])  # 1/0 raises
    with np.errstate(divide="ignore"):
        assert np.array_equal(arr, flt, equal_nan=True)
        ref = x**p
    ok = np.isfinite(ref)
    # each squaring can double a relative error: within (|p| + 2) machine epsilons of the C library's
    assert np.all(np.abs(arr[ok] - ref[ok]) <= (abs(p) + 2) * np.finfo(float).eps * np.abs(ref[ok]))
    assert exact.power(-4.0, 0.5) != exact.power(-4.0, 0.5)  # NaN, as numpy: the command turns zero


@pytest.mark.parametrize("bad", [0.0, 1.3, 1 / 3, 16.5, -17.0])
def test_a_power_that_is_not_a_half_multiple_is_refused_by_name(bad):
    with pytest.raises(ConfigError, match=r"scalars\[0\] 's'\.power: .* multiple of 1/2"):
        Controller(scalars=(ScalarSpec("s", ("speed",), power=bad),), vectors=(VectorSpec("v", "velocity"),), P=[[1.0]])


def _mapped(pid: int, library: str) -> bool:
    return library in Path(f"/proc/{pid}/maps").read_text()


@pytest.mark.slow
@pytest.mark.parametrize("realtime", [False, True])
def test_a_running_agent_loads_neither_numpy_nor_cryptography(realtime):
    """Robot processes through a lockstep episode (ticks, environment arrays) or 4 s of real time
    (poses, cells, the environment stream) with mutual TLS: no numpy, no cryptography mapped."""
    task = tasks.get("foraging")
    args = ("--duration", "30") if realtime else ()
    with LocalSwarm(task, realtime=realtime, world_args=args, say=lambda *a, **k: None) as swarm:
        if realtime:
            time.sleep(4.0)
            status = world_status(swarm.bus, swarm.keys)
            assert status is not None
            for rid, row in status.robots.items():  # every robot is commanding, and moving
                assert 0 <= row["command_age_s"] < 0.5 and row["speed_mps"] > 0, (rid, row)
        else:
            reply = swarm.run_episode(order="sequential", steps=20)
            assert reply.ok and np.asarray(reply.pos).shape == (21, task.n_robots, 2)
        world = swarm.procs["world"].pid
        assert _mapped(world, "_multiarray_umath")  # the check can see numpy where it is
        build = kernel.build_path(kernel.SOURCE.read_bytes(), kernel.cache_dir()).name
        for rid in swarm.ids:
            pid = swarm.procs[rid].pid
            assert not _mapped(pid, "_multiarray_umath"), f"{rid} loaded numpy"
            assert not _mapped(pid, "cryptography"), f"{rid} loaded cryptography"
            assert _mapped(pid, build), f"{rid} runs its law without the C kernel (built by LocalSwarm)"


@pytest.mark.parametrize("columns", [None, "123", "1", "0", "-5", "wide"])
def test_the_agents_help_is_as_wide_as_argparse_makes_it(monkeypatch, columns):
    """cliargs.terminal_columns is shutil.get_terminal_size().columns, $COLUMNS good, bad or unset."""
    if columns is None:
        monkeypatch.delenv("COLUMNS", raising=False)
    else:
        monkeypatch.setenv("COLUMNS", columns)
    assert cliargs.terminal_columns() == shutil.get_terminal_size().columns
    assert cliargs.HelpFormatter("x")._width == shutil.get_terminal_size().columns - 2
    assert cliargs.HelpFormatter("x", width=40)._width == 40


def test_an_agent_process_does_not_load_shutil_for_its_command_line():
    """argparse asks shutil for the terminal's width at every add_argument, and shutil loads zlib,
    bz2 and lzma: about 0.6 MB of a robot's memory. The agent's command line, its --help and a usage
    error, in an interpreter without site (an editable install's import hook loads shutil itself;
    a robot's wheel has none; the packages come from this interpreter's path, a venv's and the
    system's): none of them. argparse's own formatter there does, so the check can see it."""
    paths = [str(Path(__file__).resolve().parents[1])] + [p for p in sys.path if p and os.path.isdir(p)]
    code = (
        "import sys\nfrom lcv.agent.cli import main\n"
        "for argv in (['--help'], ['--swarm', 's']):\n"
        "    try:\n        main(argv)\n    except SystemExit:\n        pass\n"
        "print('AGENT', sorted({'shutil', 'zlib', 'bz2', 'lzma'} & set(sys.modules)))\n"
        "import argparse\nargparse.ArgumentParser().add_argument('--x')\n"
        "print('ARGPARSE', 'shutil' in sys.modules)\n"
    )
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(paths))
    r = subprocess.run([sys.executable, "-S", "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert "usage: python -m lcv.agent" in r.stdout and "the following arguments are required" in r.stderr, r.stderr
    assert "AGENT []" in r.stdout and "ARGPARSE True" in r.stdout, r.stdout + r.stderr
