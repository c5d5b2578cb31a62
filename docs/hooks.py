"""mkdocs hook: the reference pages' generated parts, made from the code at build time so they
cannot drift from it.

A page holds a marker line and the hook puts the text in its place:

- ``<!-- lcv:cli -->``: every ``lcv`` command's ``--help``, from the argparse parsers;
- ``<!-- lcv:scenarios -->``: every registered task's scenario parameters (name, kind, default,
  bounds, what it means), from the task definitions;
- ``<!-- lcv:inventory -->``: ``examples/lab.toml``, the inventory with every key commented;
- ``<!-- lcv:inventory-ros2 -->``: ``examples/lab-ros2.toml``, the DDS lab's;
- ``<!-- lcv:extras -->``: the install's extras and what each is for (``lcv.extras``);
- ``<!-- lcv:changelog -->``: ``CHANGELOG.md``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WIDTH = "100"  # help text wrapped the same on every machine


def _subcommands(parser: argparse.ArgumentParser):
    for action in parser._actions:  # argparse keeps its subparsers here and nowhere public
        if isinstance(action, argparse._SubParsersAction):
            seen = set()
            for name, sub in action.choices.items():
                if id(sub) not in seen:
                    seen.add(id(sub))
                    yield name, sub


def cli_reference() -> str:
    """Markdown: one section per command and subcommand, each its ``--help`` as printed."""
    os.environ["COLUMNS"] = WIDTH
    from lcv.deploy.cli import build_parser

    root = build_parser(None)
    root.prog = "lcv"
    out = ["## lcv", "", "```text", root.format_help().rstrip(), "```", ""]

    def walk(parser, prefix: str, depth: int) -> None:
        for name, sub in _subcommands(parser):
            title = f"{prefix} {name}"
            out.extend([f"{'#' * depth} {title}", "", "```text", sub.format_help().rstrip(), "```", ""])
            walk(sub, title, min(depth + 1, 4))

    walk(root, "lcv", 2)
    return "\n".join(out)


def _value(v) -> str:
    if callable(v):
        return "derived"
    return f"`{v!r}`" if isinstance(v, str) else f"`{v}`"


def scenario_reference() -> str:
    """Markdown: a table of scenario parameters per registered task."""
    from lcv import tasks

    out = []
    for d in sorted(tasks.definitions(), key=lambda d: d.id):
        out += [
            f"### {d.name} (`{d.id}`)",
            "",
            d.summary,
            "",
            "| parameter | kind | default | allowed | meaning |",
            "| --- | --- | --- | --- | --- |",
        ]
        for p in d.params:
            allowed = []
            if p.choices:
                allowed.append(" \\| ".join(p.choices))
            if p.low is not None:
                allowed.append(f">= {p.low:g}")
            if p.above is not None:
                allowed.append(f"> {p.above:g}")
            if p.high is not None:
                allowed.append(f"<= {p.high:g}")
            doc = p.doc.replace("|", "\\|")
            out.append(f"| `{p.name}` | {p.kind.__name__} | {_value(p.default)} | {', '.join(allowed)} | {doc} |")
        out.append("")
    return "\n".join(out)


def inventory_reference(name: str = "lab.toml") -> str:
    return "```toml\n" + (ROOT / "examples" / name).read_text().rstrip() + "\n```"


def extras_reference() -> str:
    from lcv.extras import EXTRAS, pip_line

    rows = ["| extra | for | install |", "| --- | --- | --- |"]
    rows += [f"| `{name}` | {what} | `{pip_line([name])}` |" for name, (what, _) in EXTRAS.items()]
    return "\n".join(rows)


def changelog() -> str:
    return (ROOT / "CHANGELOG.md").read_text()


MARKERS = {
    "<!-- lcv:changelog -->": changelog,
    "<!-- lcv:cli -->": cli_reference,
    "<!-- lcv:scenarios -->": scenario_reference,
    "<!-- lcv:inventory -->": inventory_reference,
    "<!-- lcv:inventory-ros2 -->": lambda: inventory_reference("lab-ros2.toml"),
    "<!-- lcv:extras -->": extras_reference,
}


def render(markdown: str) -> str:
    """The page with each marker replaced by its generated text."""
    for marker, make in MARKERS.items():
        if marker in markdown:
            markdown = markdown.replace(marker, make())
    return markdown


def on_page_markdown(markdown: str, **_) -> str:  # the mkdocs hook
    return render(markdown)
