"""The wheel holds every file a command reads: built here, installed into a fresh virtualenv
(outside this checkout), and run from another folder."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def test_wheel_installs_and_runs_commands_that_read_packaged_files(tmp_path):
    wheels = tmp_path / "wheels"
    src = tmp_path / "src"  # built from a copy: setuptools leaves build/ beside the sources
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", "out", "build", "*.egg-info", "__pycache__",
                                                              ".venv", ".pytest_cache", ".mypy_cache", ".ruff_cache"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(wheels), str(src)], check=True, capture_output=True, timeout=300)
    (wheel,) = wheels.glob("lcv_swarm-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for data in ("lcv/tasks/antipodal.toml", "lcv/tasks/antipodal-lab.toml", "lcv/tasks/foraging-bounds.toml"):
        assert data in names, f"{data} is not in the wheel"
    venv = tmp_path / "venv"
    # The dependencies come from this interpreter's site-packages; lcv itself only from the wheel,
    # installed by this interpreter's pip into the venv (pip --python: no pip of its own to set up)
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", str(venv)], check=True,
                   timeout=120)
    py = venv / "bin" / "python"
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "-q", str(wheel)],
                   check=True, capture_output=True, timeout=300)
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    where = subprocess.run([str(py), "-c", "import lcv, tuner; print(lcv.__file__)"], cwd=work, env=env,
                           capture_output=True, text=True, timeout=60)
    assert str(venv) in where.stdout, where.stdout + where.stderr  # not this checkout
    lcv = venv / "bin" / "lcv"
    r = subprocess.run([str(lcv), "run", "antipodal-lab", "--json", "--out", str(work / "lab")], cwd=work,
                       env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["metrics"]["completed"]
    r = subprocess.run([str(lcv), "experiment", "foraging", "--seeds", "1", "--calls", "12", "--json",
                        "--out", str(work / "exp")], cwd=work, env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert "bo_seed0" in json.loads(r.stdout)["held_out"]
