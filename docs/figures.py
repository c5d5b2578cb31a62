"""Make the pictures of the docs' "paper, reproduced" page (not part of the test suite).

    python3 docs/figures.py

Runs each of the paper's tasks with its hand-tuned P in the batch engine (``lcv run``), and the
antipodal Monte Carlo of 10,000 random P in [-1, 1] (``lcv montecarlo``), and copies their pictures
into docs/assets/paper/. Every picture is what the command draws; run it again to redo them.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ASSETS = Path(__file__).resolve().parent / "assets" / "paper"
RUNS = {
    "flocking": ["run", "flocking"],
    "cohesion": ["run", "cohesion"],
    "pattern": ["run", "pattern"],
    "antipodal": ["run", "antipodal"],
    "foraging": ["run", "foraging"],
}


def main() -> int:
    ASSETS.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        for name, argv in RUNS.items():
            out = Path(tmp) / name
            subprocess.run(
                [sys.executable, "-m", "lcv", *argv, "--out", str(out)], check=True, stdin=subprocess.DEVNULL
            )
            shutil.copy(out / "trajectory.png", ASSETS / f"{name}.png")
        out = Path(tmp) / "montecarlo"
        subprocess.run(
            [sys.executable, "-m", "lcv", "montecarlo", "antipodal", "--trials", "10000", "--out", str(out)],
            check=True,
            stdin=subprocess.DEVNULL,
        )
        shutil.copy(out / "histogram.png", ASSETS / "antipodal-montecarlo.png")
    print(f"wrote {ASSETS}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
