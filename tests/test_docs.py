"""The user's documents: the README is a front page, no page speaks of how the software was made,
the docs site builds strictly with its generated reference, and every link resolves."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TEST_COMMAND = "python3 -m pip install -e '.[test]' && python3 -m ruff check . && python3 -m mypy && python3 -m pytest"
HISTORY = re.compile(
    r"\bsessions? \d+|\bphases? \d+|\bsittings?\b|\bhost was (slow|fast)|\bturn ago\b"
    r"|\bprevious revision\b|\bbefore this (session|change)\b",
    re.I,
)


def user_documents() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def test_the_readme_is_a_front_page():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 200, f"README.md has {len(lines)} lines"
    text = "\n".join(lines)
    assert "python3 -m pip install -e '.[viz,record]' && lcv up cohesion" in text
    assert TEST_COMMAND in text
    assert "../shared" not in text


@pytest.mark.parametrize("page", user_documents(), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_user_document_speaks_of_development_history(page):
    found = [m.group(0) for m in HISTORY.finditer(page.read_text())]
    assert not found, f"{page.relative_to(ROOT)}: {found}"


def test_the_history_check_catches_what_it_is_for():
    for text in ("as measured in session 17", "Phase 2 figures", "while the host was slow", "the previous revision"):
        assert HISTORY.search(text), text


def test_the_readmes_links_into_the_docs_resolve():
    for target in re.findall(r"\]\(([^)#]+)\)", (ROOT / "README.md").read_text()):
        if not target.startswith("http"):
            assert (ROOT / target).exists(), target


def test_the_ci_runs_the_readmes_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    assert TEST_COMMAND in ci


def test_the_cli_reference_is_generated_from_every_parser():
    sys.path.insert(0, str(ROOT / "docs"))
    try:
        import hooks
    finally:
        sys.path.remove(str(ROOT / "docs"))
    from lcv.deploy.cli import BUILT_IN, ROLE_COMMANDS

    text = hooks.cli_reference()
    for command in (*BUILT_IN, *ROLE_COMMANDS):
        assert f"## lcv {command}\n" in text, command
    for nested in ("lcv params set", "lcv params get", "lcv pki init"):
        assert f"# {nested}\n" in text, nested
    assert "--trials TRIALS" in text  # a command's options, as argparse prints them
    assert "<!-- lcv:" not in hooks.render((ROOT / "docs" / "reference" / "cli.md").read_text())


def test_the_docs_site_builds_strictly(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env={**__import__("os").environ, "NO_MKDOCS_2_WARNING": "1"},
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    api = (tmp_path / "site" / "reference" / "api" / "index.html").read_text()
    assert "run_episode" in api and "Swarm" in api and "set_params" in api  # from the docstrings
    cli = (tmp_path / "site" / "reference" / "cli" / "index.html").read_text()
    assert "lcv montecarlo" in cli and "lcv-swarm" in cli
    scenarios = (tmp_path / "site" / "reference" / "scenarios" / "index.html").read_text()
    assert "goal_tolerance_m" in scenarios


def test_the_tree_is_formatted_as_ruff_formats_it():
    r = subprocess.run(
        [sys.executable, "-m", "ruff", "format", "--check", "."], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
