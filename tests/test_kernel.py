"""The C kernel (lcv.kernel) gives bitwise the numpy law's commands, and so the lean law's
(tests/test_lean.py), through the batch engine's entry and a robot's; the batch engine gives the
same episodes with it and without it, and so does a robot's agent."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lcv import kernel, lean, measures, tasks, wire
from lcv.controller import Controller, ScalarSpec, VectorSpec
from lcv.tasks.conformance import kernel_mismatches, lean_view
from lcv.world import batch
from tests.test_lean import TASKS, _small, _task_for, degenerate_cases, random_controller, random_states

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def lib():
    """This machine's build: the suite needs a C compiler (cc), as the README says."""
    built = kernel.library()
    assert built is not None, "the C kernel did not build: is a C compiler (cc) installed?"
    return built


def test_the_kernel_knows_every_measurement_of_the_library(lib):
    scalars, vectors = kernel.names(lib)
    assert sorted(scalars) == sorted(measures.SCALARS) and len(set(scalars)) == len(scalars)
    assert sorted(vectors) == sorted(measures.VECTORS) and len(set(vectors)) == len(vectors)


@pytest.mark.parametrize("name", TASKS)
def test_the_kernel_is_the_numpy_law_for_presets_and_random_controllers(lib, name):
    task = _small(name)
    rng = np.random.default_rng(abs(hash(name)) % 2**32)
    for trial in range(12):
        pos, vel, env = random_states(task, rng, B=8)
        controller = task.preset if trial == 0 else random_controller(task, rng)
        assert kernel_mismatches(task, controller, pos, vel, env, lib) == [], f"trial {trial}"


@pytest.mark.parametrize("name", TASKS)
def test_the_kernel_is_the_numpy_law_in_degenerate_states(lib, name):
    task = _small(name)
    for label, c, pos, vel, env in degenerate_cases(task, 4):
        assert kernel_mismatches(task, c, pos, vel, env, lib) == [], label


def _partial(view: lean.View, keep: list[int], g: tuple[int, ...]) -> lean.View:
    """The view a robot builds from its neighbour table (or a world snapshot with stale rows):
    candidates ``keep`` only, as lists, nobody to skip."""
    return dataclasses.replace(
        view,
        nb_pos=[view.nb_pos[k] for j in keep for k in (2 * j, 2 * j + 1)],
        nb_vel=[view.nb_vel[k] for j in keep for k in (2 * j, 2 * j + 1)],
        nb_group=[g[j] for j in keep],
        skip=-1,
    )


@pytest.mark.parametrize("name", TASKS)
def test_a_robots_c_law_is_the_lean_law_on_every_view_it_builds(lib, name):
    """Whole snapshots (lockstep), some candidates only (real time), no candidate at all, and the
    degenerate states: the C law for one robot gives lean's command bit for bit."""
    task = _small(name)
    rng = np.random.default_rng(abs(hash(name)) % 2**32 + 1)
    g = task.group_ids
    cases = [
        ("random", c, *random_states(task, rng, B=2))
        for c in [task.preset, *(random_controller(task, rng) for _ in range(6))]
    ]
    cases += list(degenerate_cases(task, 2))
    for label, c, pos, vel, env in cases:
        one, ref = kernel.view_law(task, c, lib), lean.Law.of(c, task.goal_tolerance_m)
        assert one is not None, label
        for b in range(pos.shape[0]):
            for i in range(task.n_robots):
                whole = lean_view(task, b, i, pos, vel, env)
                others = [j for j in range(task.n_robots) if j != i]
                for view in (
                    whole,
                    _partial(whole, [j for j in others if rng.random() < 0.6], g),
                    _partial(whole, [], g),
                ):
                    got, want = np.array(one.command(view)), np.array(ref.command(view))
                    assert got.tobytes() == want.tobytes(), (label, b, i, view.skip, got, want)


def test_a_view_whose_sequences_disagree_is_refused_before_the_c_reads_them(lib):
    task = _small("foraging")
    one = kernel.view_law(task, task.preset, lib)
    assert one is not None
    pos, vel, env = random_states(task, np.random.default_rng(2), B=1)
    view = lean_view(task, 0, 1, pos, vel, env)
    assert np.isfinite(one.command(view)).all()
    for bad, what in [
        (dict(nb_pos=view.nb_pos[:-2]), "position"),
        (dict(nb_vel=view.nb_vel[:-1]), "velocity"),
        (dict(counters=list(view.counters)[:-1]), "counters"),
    ]:
        with pytest.raises(ValueError, match=what):
            one.command(dataclasses.replace(view, **bad))


def test_a_robot_without_a_build_runs_lean_and_never_compiles(monkeypatch, tmp_path):
    """prebuilt() loads a whole build or gives None: an empty cache stays empty (no compiler is
    run on a robot); a launcher's library() builds, and then prebuilt() finds it."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    kernel.prebuilt.cache_clear()
    kernel.library.cache_clear()
    task = tasks.get("antipodal")
    try:
        assert kernel.prebuilt() is None and kernel.view_law(task, task.preset) is None
        assert not (tmp_path / "lcv").exists()
        kernel.prebuilt.cache_clear()
        assert kernel.library() is not None
        assert kernel.prebuilt() is not None and kernel.view_law(task, task.preset) is not None
    finally:
        kernel.prebuilt.cache_clear()
        kernel.library.cache_clear()


LOCKSTEP_TASKS = [n for n in TASKS if tasks.get(n).environment is None]  # what answer_tick reads


STAMP, VERSION = 1.7e9 + 0.125, 3  # the answers' wall time [s] and parameter version


def _answer(one, payload: bytes, episode: str, n: int, i: int):
    return one.answer_tick(payload, STAMP, episode.encode(), f"r{i}".encode(), n, i, VERSION)


def _tick_answer(task, controller: Controller, payload: bytes, episode: str, i: int):
    """What the agent's Python path answers to a lockstep tick, or None where it answers nothing:
    lcv.wire's decode, the agent's checks (_on_tick), the lean law of its snapshot view, and the
    Command lcv.wire encodes for it."""
    from lcv.agent.neighbours import snapshot_view
    from lcv.errors import WireError

    try:
        t = wire.decode(payload, "s/tick", wire.Tick)
    except WireError:
        return None
    N = task.n_robots
    if t.episode != episode or t.robots is not None or t.pos.shape != (N, 2) or t.vel.shape != (N, 2) or t.env:
        return None
    view = snapshot_view(task, i, t.pos, t.vel, None)
    v = lean.Law.of(controller, task.goal_tolerance_m).command(view)
    command = wire.encode(wire.Command(id=f"r{i}", episode=episode, tick=t.tick, vel=v, version=VERSION, stamp=STAMP))
    return t.tick, v, view.pos, command


def _bits(answer) -> bytes:
    tick, v, pos, command = answer
    return tick.to_bytes(8, "little") + np.array([*v, *pos]).tobytes() + command


@pytest.mark.parametrize("name", LOCKSTEP_TASKS)
def test_a_lockstep_tick_read_in_c_is_the_wire_decode_and_the_lean_law(lib, name):
    """Ticks as the world encodes them (random states and controllers, episodes of any text and
    length, ticks up to 2^63 - 1): the C reader's answer is lcv.wire's decode and lean's command,
    bit for bit, and the Command it writes is lcv.wire's encoding of it, byte for byte, for every
    robot."""
    task = _small(name)
    rng = np.random.default_rng(abs(hash(name)) % 2**32 + 2)
    N = task.n_robots
    for trial in range(8):
        pos, vel, _ = random_states(task, rng, B=1)
        c = task.preset if trial == 0 else random_controller(task, rng)
        one = kernel.view_law(task, c, lib)
        assert one is not None
        episode = ["e1", "épisode-ü", "x" * 40, uuid_like(rng), "y" * 300][trial % 5]
        tick = int([0, 127, 128, 2**16, 2**40, 2**63 - 1, 5, 70000][trial])
        payload = wire.encode(wire.Tick(episode=episode, tick=tick, robots=None, pos=pos[0], vel=vel[0]))
        for i in range(N):
            got = _answer(one, payload, episode, N, i)
            want = _tick_answer(task, c, payload, episode, i)
            assert got is not None and want is not None and _bits(got) == _bits(want), (trial, i, got, want)


def uuid_like(rng) -> str:
    return bytes(rng.integers(0, 256, 6, dtype=np.uint8)).hex()


def test_the_c_tick_reader_reads_less_than_the_wire_never_more(lib):
    """Every byte of a tick set to other values, the tick cut short or lengthened, and ticks the
    agent must not answer (another episode or robot count, a NaN, robots listed, an environment,
    a tick beyond 2^63 - 1): wherever the C answers, the Python path gives that same answer;
    everything else is left to the Python path (None)."""
    task = tasks.get("antipodal")
    N, episode = task.n_robots, "e1"
    one = kernel.view_law(task, task.preset, lib)
    assert one is not None
    rng = np.random.default_rng(9)
    pos, vel, _ = random_states(task, rng, B=1)
    base = wire.encode(wire.Tick(episode=episode, tick=300, robots=None, pos=pos[0], vel=vel[0]))
    variants = [base[:k] for k in range(len(base))] + [base + b"\x00", base + b"\xc0"]
    for k in range(len(base)):
        for b in {0x00, 0x01, 0x7F, 0x80, 0xC0, 0xFF, base[k] ^ 0x01, base[k] ^ 0x10, base[k] ^ 0x80}:
            if b != base[k]:
                variants.append(base[:k] + bytes([b]) + base[k + 1 :])
    answered = agreed = 0
    for payload in variants:
        for i in (0, N - 1):
            got, want = _answer(one, payload, episode, N, i), _tick_answer(task, task.preset, payload, episode, i)
            if got is not None:
                answered += 1
                assert want is not None and _bits(got) == _bits(want), payload.hex()
            agreed += got is None and want is None
    assert answered > 1000 and agreed > 1000  # both kinds of mutation were met (float bytes, structure)
    refused = {
        "another episode": wire.Tick(episode="e2", tick=1, robots=None, pos=pos[0], vel=vel[0]),
        "another robot count": wire.Tick(episode=episode, tick=1, robots=None, pos=pos[0, :-1], vel=vel[0, :-1]),
        "a NaN": wire.Tick(episode=episode, tick=1, robots=None, pos=np.where(pos[0] > 0, np.nan, pos[0]), vel=vel[0]),
        "robots listed": wire.Tick(episode=episode, tick=1, robots=("r0",), pos=pos[0], vel=vel[0]),
        "an environment": wire.Tick(
            episode=episode, tick=1, robots=None, pos=pos[0], vel=vel[0], env={"counters": np.zeros(3)}
        ),
    }
    for what, t in refused.items():
        assert _answer(one, wire.encode(t), episode, N, 0) is None, what
    too_late = base.replace(b"\xa4tick\xcd\x01\x2c", b"\xa4tick\xcf" + (2**63).to_bytes(8, "big"))
    assert too_late != base and _answer(one, too_late, episode, N, 0) is None
    assert _tick_answer(task, task.preset, too_late, episode, 0) is None  # the wire refuses it too


def _one_measure_controller(task: tasks.Task, name: str) -> Controller:
    """A controller whose command moves with measurement ``name`` (and is never clipped)."""
    if name in measures.SCALARS:
        scalars, vectors = (ScalarSpec("x", (name,)),), (VectorSpec("u", "velocity"),)
    else:
        scalars, vectors = (ScalarSpec("x", ("one",)),), (VectorSpec("u", name),)
    return Controller(scalars=scalars, vectors=vectors, P=[[1e-6]], max_speed_mps=task.max_speed_mps)


def _nudged_source(name: str) -> bytes:
    """kernel.c with measurement ``name`` (its one ``case`` line) off by 1e-9."""
    source = kernel.SOURCE.read_text()
    case = ("S_" if name in measures.SCALARS else "V_") + name.upper()
    line = re.compile(rf"(case {case}: )return (.*);$", re.M)
    assert len(line.findall(source)) == 1, f"no single case line for {name}"
    if name in measures.SCALARS:
        edited = line.sub(r"\1return (\2) + 1e-9;", source)
    else:
        edited = line.sub(r"\1{ vec t = \2; t.x += 1e-9; t.y += 1e-9; return t; }", source)
    return edited.encode()


@pytest.mark.parametrize("name", sorted({*measures.SCALARS, *measures.VECTORS}))
def test_a_measure_changed_in_the_kernel_only_is_caught(lib, tmp_path, name):
    """Nudge one measurement in kernel.c by 1e-9: the conformance check finds the commands that
    differ; the unchanged source on the same states agrees."""
    task = _task_for(name)
    controller = _one_measure_controller(task, name)
    pos, vel, env = random_states(task, np.random.default_rng(3), B=4)
    assert kernel_mismatches(task, controller, pos, vel, env, lib) == []
    nudged = kernel.load(kernel.build(_nudged_source(name), tmp_path))
    found = kernel_mismatches(task, controller, pos, vel, env, nudged, limit=10_000)
    assert found, name


@pytest.mark.parametrize("order", batch.ORDERS)
@pytest.mark.parametrize("name", TASKS)
def test_the_batch_engine_gives_the_same_episodes_with_and_without_the_kernel(monkeypatch, lib, name, order):
    task = _small(name)
    rng = np.random.default_rng(5)
    B = 6
    pos0, vel0 = batch.spawns(task, range(B))
    P = np.asarray(task.preset.P_array) * rng.uniform(0.5, 1.5, (B,) + task.preset.shape)
    steps = min(task.steps, 60)
    assert kernel.for_task(task, task.preset) is not None
    compiled = batch.run(task, task.preset, pos0, vel0, P=P, order=order, steps=steps, record=True)
    monkeypatch.setattr(kernel, "library", lambda: None)
    assert kernel.for_task(task, task.preset) is None
    numpy = batch.run(task, task.preset, pos0, vel0, P=P, order=order, steps=steps, record=True)
    assert compiled.pos.tobytes() == numpy.pos.tobytes() and compiled.vel.tobytes() == numpy.vel.tobytes()
    if task.cost is not None:
        assert compiled.costs.tobytes() == numpy.costs.tobytes()


def test_what_the_kernel_cannot_serve_goes_to_numpy(lib, monkeypatch):
    task = tasks.get("antipodal")
    assert kernel.for_task(task, task.preset, lib) is not None
    from lcv import lean

    for library in (lean, measures):  # a measurement added by a plugin, in both Python paths
        monkeypatch.setitem(library.SCALARS, "brand_new", lambda m: m.scalar("one"))
    unknown = Controller(
        scalars=(ScalarSpec("x", ("brand_new",)),),
        vectors=(VectorSpec("u", "goal_unit"),),
        P=[[1.0]],
        max_speed_mps=1.0,
    )
    assert kernel.for_task(task, unknown, lib) is None
    monkeypatch.setenv(kernel.ENV, "numpy")
    kernel.library.cache_clear()
    try:
        assert kernel.library() is None and kernel.for_task(task, task.preset) is None
    finally:
        monkeypatch.delenv(kernel.ENV)
        kernel.library.cache_clear()
    assert kernel.library() is not None


def test_a_failed_build_leaves_nothing_behind(tmp_path):
    with pytest.raises(subprocess.CalledProcessError):
        kernel.build(b"this is not C", tmp_path)
    assert list(tmp_path.iterdir()) == []
    good = kernel.build(kernel.SOURCE.read_bytes(), tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [good.name, good.name + ".sha256"]
    assert kernel.build(kernel.SOURCE.read_bytes(), tmp_path) == good  # built once


def test_without_a_compiler_the_monte_carlo_says_so_and_gives_the_same_costs(tmp_path):
    """No cc: one warning, the numpy law, the same summary as with the kernel."""
    out: dict[str, dict] = {}
    for label, extra in [("compiled", {}), ("numpy", {"CC": str(tmp_path / "no-such-cc")})]:
        env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / f"cache-{label}"), **extra)
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "lcv",
                "montecarlo",
                "antipodal",
                "--trials",
                "300",
                "--out",
                str(tmp_path / label),
                "--json",
            ],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
            stdin=subprocess.DEVNULL,
        )
        assert r.returncode == 0, r.stderr
        warned = "the C kernel could not be built" in r.stderr
        assert warned == (label == "numpy"), r.stderr
        out[label] = json.loads(r.stdout)
        assert (tmp_path / label / "histogram.png").is_file()
    assert r.stderr.count("the C kernel could not be built") == 1
    for k in ("min", "median", "mean", "max", "percentiles", "best_P", "preset_cost"):
        assert out["compiled"][k] == out["numpy"][k], k


@pytest.mark.parametrize("damage", ["torn", "no digest"])
def test_a_damaged_build_in_the_cache_is_built_again_not_loaded(monkeypatch, tmp_path, damage):
    """Loading a torn shared library can kill the process (SIGBUS): it is checked first."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    path = kernel.build(kernel.SOURCE.read_bytes(), kernel.cache_dir())
    whole = path.read_bytes()
    if damage == "torn":  # a crash after the rename, before the data reached the disk, say
        path.write_bytes(whole[:1000])
    else:
        path.with_name(path.name + ".sha256").unlink()
    kernel.library.cache_clear()
    try:
        lib = kernel.library()
        assert lib is not None and kernel.names(lib)[0]
        assert path.read_bytes() == whole
    finally:
        kernel.library.cache_clear()


def test_arrays_of_the_wrong_shape_are_refused_before_the_c_reads_them(lib):
    task = _small("foraging")
    compiled = kernel.for_task(task, task.preset, lib)
    assert compiled is not None
    pos, vel, env = random_states(task, np.random.default_rng(1), B=3)
    P = np.broadcast_to(task.preset.P_array, (3,) + task.preset.shape)
    J = np.arange(task.n_robots)
    assert compiled(pos, vel, env, J, P).shape == (3, task.n_robots, 2)
    short = {k: v[:, :-1] for k, v in env.items()}
    for args, what in [
        ((pos[:, :-1], vel[:, :-1], env, J[:-1], P), "pos"),
        ((pos, vel[:2], env, J, P), "vel"),
        ((pos, vel, env, J, P[:, :, :-1]), "P"),
        ((pos, vel, short, J, P), "counters"),
        ((pos, vel, env, J + 1, P), "robot indices"),
    ]:
        with pytest.raises(ValueError, match=what):
            compiled(*args)


def test_ctrl_c_stops_a_large_monte_carlo_split_over_threads_at_once(tmp_path):
    """The rows' threads end within a tick of a Ctrl-C, not when their shares are done (400k
    trials take about 16 s here; before the stop flag, the command exited 15.7 s after SIGINT)."""
    p = subprocess.Popen(
        [sys.executable, "-m", "lcv", "montecarlo", "antipodal", "--trials", "400000", "--out", str(tmp_path / "mc")],
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        time.sleep(2.5)  # started (0.4 s) and computing
        assert p.poll() is None
        p.send_signal(signal.SIGINT)
        t0 = time.monotonic()
        _, err = p.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)
    assert p.returncode == 130 and "interrupted" in err, err
    assert took < 5.0, f"exited {took:.1f} s after Ctrl-C"
    assert not (tmp_path / "mc" / "summary.json").exists()
