"""The wheel holds every file a command reads: built here, installed into a fresh virtualenv
(outside this checkout), and run from another folder."""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The project's wheel, built from a copy (setuptools leaves build/ beside the sources)."""
    tmp = tmp_path_factory.mktemp("wheel")
    wheels, src = tmp / "wheels", tmp / "src"
    shutil.copytree(
        ROOT,
        src,
        symlinks=True,
        ignore=shutil.ignore_patterns(
            ".git",
            "out",
            "build",
            "site",
            "*.egg-info",
            "__pycache__",
            ".venv",
            ".pytest_cache",
            ".mypy_cache",
            ".ruff_cache",
        ),
    )
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(wheels), str(src)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (found,) = wheels.glob("lcv_swarm-*.whl")
    return found


def test_the_wheels_only_top_level_import_package_is_lcv(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"lcv"}, tops
    for role in ("agent", "world", "world/lab", "tuner", "deploy", "transport"):
        assert f"lcv/{role}/__init__.py" in names, role
    for folder in ("agent", "world", "tuner", "deploy", "transport"):  # the layout the project keeps
        assert (ROOT / folder / "__init__.py").is_file() and (ROOT / "lcv" / folder).is_symlink()


def test_the_extras_module_names_the_extras_pyproject_declares():
    import tomllib

    from lcv.extras import EXTRAS

    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert set(EXTRAS) <= set(declared)
    assert set(declared) - set(EXTRAS) == {"all", "docs", "test"}
    everything = declared["all"][0]
    assert all(name in everything for name in EXTRAS), everything


def test_the_core_install_leaves_the_extras_out_and_runs_a_swarm(wheel, tmp_path):
    """A fresh virtualenv (no system site-packages) with the core install only, as a robot computer
    or a world's computer has it: no tuner, plotting, recording or SSH libraries; the agent's
    command line works; a lockstep episode runs through a world and robot processes over mutual
    TLS; a command that needs an extra says the pip line and exits 2."""
    venv = tmp_path / "core"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    r = subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(py), "install", "-q", str(wheel)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    listed = subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(py), "list", "--format=json"],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    installed = {p["name"].lower() for p in json.loads(listed.stdout)}
    for extra in ("scikit-optimize", "matplotlib", "asyncssh", "foxglove-sdk", "rosbags", "cma", "scipy", "mcap"):
        assert extra not in installed, extra
    size_mb = sum(f.stat().st_size for f in venv.rglob("*") if f.is_file() and not f.is_symlink()) / 2**20
    print(f"core install: {len(installed)} packages, {size_mb:.0f} MB in the venv")
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    lcv = venv / "bin" / "lcv"
    r = subprocess.run([str(lcv), "agent", "--help"], cwd=work, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "--swarm" in r.stdout, r.stderr
    episode = "import lcv; ep = lcv.run_episode('antipodal', engine='distributed'); print(ep.engine, round(ep.cost, 3))"
    r = subprocess.run([str(py), "-c", episode], cwd=work, env=env, capture_output=True, text=True, timeout=300)
    assert r.stdout.split() == ["distributed", "265.381"], r.stdout + r.stderr[-2000:]
    for argv, line in (
        (["tune", "antipodal"], "pip install 'lcv-swarm[tune,viz]'"),
        (["up", "cohesion"], "pip install 'lcv-swarm[record,viz]'"),
        (["deploy", "check", "--inventory", str(ROOT / "examples" / "lab.toml")], "pip install 'lcv-swarm[deploy]'"),
    ):
        r = subprocess.run([str(lcv), *argv], cwd=work, env=env, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and r.stderr.strip().endswith(line), (argv, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and "Error" not in r.stderr, r.stderr
    assert not list(work.iterdir())  # nothing was written before the refusal


def test_wheel_installs_and_runs_commands_that_read_packaged_files(wheel, tmp_path):
    names = set(zipfile.ZipFile(wheel).namelist())
    for data in ("lcv/tasks/antipodal.toml", "lcv/tasks/antipodal-lab.toml", "lcv/tasks/foraging-bounds.toml"):
        assert data in names, f"{data} is not in the wheel"
    venv = tmp_path / "venv"
    # The dependencies come from this interpreter's site-packages (a path line in a .pth file: that
    # folder's own .pth files, this checkout's editable finder among them, are not run); lcv itself
    # only from the wheel, installed by this interpreter's pip (pip --python: no pip of its own)
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    own = subprocess.run(
        [str(py), "-c", "import site; print(site.getsitepackages()[0])"],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    ).stdout.strip()
    Path(own, "outer.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "-q", str(wheel)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    where = subprocess.run(
        [str(py), "-c", "import lcv.tuner, lcv; print(lcv.__file__)"],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert str(venv) in where.stdout, where.stdout + where.stderr  # not this checkout
    lcv = venv / "bin" / "lcv"
    r = subprocess.run(
        [str(lcv), "run", "antipodal-lab", "--json", "--out", str(work / "lab")],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["metrics"]["completed"]
    r = subprocess.run(
        [str(lcv), "experiment", "foraging", "--seeds", "1", "--calls", "12", "--json", "--out", str(work / "exp")],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert "bo_seed0" in json.loads(r.stdout)["held_out"]
