"""The Python API (``import lcv``): the same numbers as the CLI, a swarm of real processes that
hot-swaps and e-stops, one error root, and examples in the README and the docs that run as written."""

from __future__ import annotations

import importlib.metadata
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import lcv
from lcv.deploy.local import PortTaken
from lcv.deploy.remote import HostError
from lcv.world.lockstep import RobotFailure

ROOT = Path(__file__).resolve().parents[1]
HAND_TUNED = [[-0.01, 0, 0.8], [0, 0.05, 0], [0, -0.1, -0.1], [0, 0.1, 0]]


def test_every_public_name_resolves_and_the_version_is_the_packages():
    for name in lcv.__all__:
        assert getattr(lcv, name) is not None, name
    assert lcv.__version__ == importlib.metadata.version("lcv-swarm")
    with pytest.raises(AttributeError):
        lcv.no_such_name  # noqa: B018


def test_import_lcv_loads_no_numpy_and_no_role():
    """A robot's agent imports lcv.agent, so lcv itself must stay light."""
    code = "import sys, lcv; print(sorted(m for m in ('numpy', 'zenoh', 'lcv.api', 'lcv.tasks') if m in sys.modules))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.stdout.strip() == "[]", r.stdout + r.stderr


def test_episodes_give_the_golden_figures_in_both_orders():
    seq = lcv.run_episode("antipodal")
    assert seq.cost == pytest.approx(265.381, abs=5e-4) and seq.metrics["completed"]
    syn = lcv.run_episode(lcv.task("antipodal"), order="synchronous")
    assert syn.cost == pytest.approx(291.107, abs=5e-4)
    assert seq.trajectory.pos.shape == (101, 4, 2) and seq.to_json()["cost"] == seq.cost


def test_scenario_parameters_and_controller_tables():
    t = lcv.task("cohesion", robots=9)
    assert t.n_robots == 9 and "cohesion" in lcv.list_tasks()
    slow = lcv.run_episode("antipodal", {"P": np.array(HAND_TUNED) * 0.0})
    assert slow.cost > 399  # nobody moves: each robot away from its goal for 100 ticks
    assert lcv.load_controller(lcv.task("antipodal")).P == lcv.task("antipodal").preset.P


def test_monte_carlo_matches_its_own_best_row():
    mc = lcv.monte_carlo("antipodal", trials=300, low=-1, high=1, seed=3)
    assert mc.costs.shape == (300,) and mc.min == mc.costs.min() and mc.best_P.shape == (4, 3)
    again = lcv.run_episode("antipodal", {"P": mc.best_P.tolist()}, seed=3)
    assert again.cost == pytest.approx(mc.min, rel=1e-12)
    assert mc.preset_cost == pytest.approx(265.381, abs=5e-4)


def test_tuner_ask_tell_and_tune_to_a_budget(tmp_path):
    tuner = lcv.Tuner("antipodal", optimizer="random", calls=6, bounds=(-0.8, 0.8), seed=1)
    for _ in range(6):
        (c,) = tuner.ask()
        assert np.all(np.abs(np.array(c.P)) <= 0.8)
        tuner.tell([c], [lcv.run_episode("antipodal", c).cost])
    best, cost = tuner.best
    assert cost == min(cost for _, cost in tuner.told) and isinstance(best, lcv.Controller)
    tuned = lcv.tune("antipodal", optimizer="random", calls=5, seed=1, out=tmp_path / "t")
    assert len(tuned.trials) == 5 and tuned.best_cost == min(t["cost"] for t in tuned.trials)
    assert (tmp_path / "t" / "best.toml").is_file()
    assert lcv.run_episode("antipodal", tuned.best).cost == pytest.approx(tuned.best_cost, rel=1e-12)


def test_bad_input_is_a_user_error_under_the_one_root():
    with pytest.raises(lcv.UserError, match="engine 'gpu': choose one of batch, distributed"):
        lcv.run_episode("antipodal", engine="gpu")
    with pytest.raises(lcv.UnknownNameError, match="did you mean 'antipodal'"):
        lcv.task("antipodl")
    with pytest.raises(lcv.ConfigError):
        lcv.run_episode("antipodal", {"P": [[1, 2]]})
    for cls in (RobotFailure, HostError, PortTaken, lcv.UserError, lcv.EpisodeError, lcv.WireError):
        assert issubclass(cls, lcv.LcvError), cls


@pytest.mark.slow
def test_a_swarm_of_processes_runs_hot_swaps_and_estops():
    with lcv.Swarm("antipodal") as swarm:
        assert swarm.ids == ("r0", "r1", "r2", "r3")
        ep = swarm.run_episode()
        assert ep.engine == "distributed"
        assert ep.cost == lcv.run_episode("antipodal").cost  # the two engines, to the last bit
        swapped = swarm.set_params({"P": (np.array(HAND_TUNED) * 0.5).tolist()})
        assert sorted(swapped["applied"]) == list(swarm.ids) and not swapped["rejected"]
        half = lcv.task("antipodal").preset.with_P((np.array(HAND_TUNED) * 0.5).tolist())
        assert swarm.robot("r2").digest == half.digest()
        stopped = swarm.estop()
        assert sorted(stopped["confirmed"]) == list(swarm.ids) and swarm.robot("r0").estopped
        held = swarm.run_episode()
        assert held.cost > 399 and np.all(held.trajectory.pos[-1] == held.trajectory.pos[0])
        swarm.release()
        assert not swarm.robot("r0").estopped
        assert swarm.run_episode(controller=half).cost == lcv.run_episode("antipodal", half).cost


def python_blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def run_blocks(blocks: list[str], where: Path, cwd: Path) -> None:
    """Run a page's Python blocks in order, in one namespace, as a reader pasting them would."""
    assert blocks, f"{where} has no Python example"
    namespace: dict = {"__name__": "__main__"}
    import os

    old = os.getcwd()
    os.chdir(cwd)
    try:
        for i, block in enumerate(blocks):
            exec(compile(block, f"{where}:block{i + 1}", "exec"), namespace)
    finally:
        os.chdir(old)


def test_the_readmes_first_python_example_runs_as_written(tmp_path):
    run_blocks(python_blocks((ROOT / "README.md").read_text())[:1], ROOT / "README.md", tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize(
    "page",
    sorted(
        p.relative_to(ROOT / "docs").as_posix() for p in (ROOT / "docs").rglob("*.md") if python_blocks(p.read_text())
    ),
)
def test_the_docs_python_examples_run_as_written(page, tmp_path):
    run_blocks(python_blocks((ROOT / "docs" / page).read_text()), ROOT / "docs" / page, tmp_path)


def test_the_conformance_check_takes_the_taskdef_the_docs_register():
    from lcv.tasks import conformance, definition

    conformance.check(definition("flocking"))  # a TaskDef, as lcv.register_task takes it
    conformance.check(lcv.task("flocking", robots=5))
