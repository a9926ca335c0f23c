"""Every ``connav …`` command line of README.md and docs/*.md names a command that exists:
each one's command words run with ``--help`` exit 0."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from typer.main import get_command
from typer.testing import CliRunner

from connav.cli import app

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
_INLINE = re.compile(r"`(connav [^`]*)`")


def command_lines(text: str) -> list[str]:
    """The ``connav …`` lines of a page: those in fenced code blocks and inline code spans."""
    found: list[str] = []
    fenced = False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if fenced and line.strip().startswith("connav "):
            found.append(line.strip())
        elif not fenced:
            found.extend(_INLINE.findall(line))
    return found


def _find(root: object, path: list[str]) -> object | None:
    """The command at ``path`` below ``root``; None if a word names none."""
    cmd: object | None = root
    for w in path:
        cmd = getattr(cmd, "commands", {}).get(w)
    return cmd


def command_paths(line: str) -> list[list[str]]:
    """The command words of a line (``head train|eval`` gives two) up to the first option or
    argument: a group's next word is taken as its command (an unknown one fails ``--help``),
    a command's next word is its argument."""
    root = get_command(app)
    paths: list[list[str]] = [[]]
    for word in line.split()[1:]:
        if word.startswith("-"):
            break
        grown: list[list[str]] = []
        extended = False
        for path in paths:
            if hasattr(_find(root, path), "commands"):
                grown.extend([*path, alt] for alt in word.split("|"))
                extended = True
            else:
                grown.append(path)  # a command (arguments follow) or an unknown word
        paths = grown
        if not extended:
            break
    return paths


def test_the_pages_name_commands() -> None:
    lines = [line for page in PAGES for line in command_lines(page.read_text())]
    assert len(lines) > 30  # the parser finds the README's block and the pages' commands
    assert (
        "connav sweep grid.yaml --db results.sqlite --executor process        # all cores" in lines
    )


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_documented_command_exists(page: Path) -> None:
    runner = CliRunner()
    checked: set[tuple[str, ...]] = set()
    for line in command_lines(page.read_text()):
        for path in command_paths(line):
            if tuple(path) in checked:
                continue
            checked.add(tuple(path))
            res = runner.invoke(app, [*path, "--help"])
            assert res.exit_code == 0, (
                f"{page.name}: `{line}` → connav {' '.join(path)}: {res.output}"
            )


def test_a_command_that_does_not_exist_is_caught() -> None:
    runner = CliRunner()
    for line in (
        "connav episode bacth --scene h0",
        "connav nosuch --db x",
        "connav head train|evl",
    ):
        results = [runner.invoke(app, [*p, "--help"]).exit_code for p in command_paths(line)]
        assert any(code != 0 for code in results), line
