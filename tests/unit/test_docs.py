"""The README and docs/ name only commands and files that exist: every `orchardgen ...` command they quote
resolves to a real command whose --help runs, every repository path they quote is there, and docs/cli.md is
the table the CLI itself gives (tools/cli_doc.py)."""

import re
import runpy

import click
import pytest

from tests.helpers import ROOT

PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "bench" / "README.md"]
TOP = ("orchardgen/", "configs/", "blender_scenes/", "datasets/", "studies/", "trees/", "tests/", "bench/",
       "docs/", "tools/", ".ci/")


def code_of(text: str) -> str:
    """The code of a page: fenced and indented blocks and inline `spans`."""
    fenced = re.findall(r"```[a-z]*\n(.*?)```", text, flags=re.S)
    indented = [ln[4:] for ln in text.splitlines() if ln.startswith("    ")]
    spans = re.findall(r"`([^`\n]+)`", re.sub(r"```.*?```", "", text, flags=re.S))
    return "\n".join([*fenced, *indented, *spans])


def quoted_commands():
    out = set()
    for page in PAGES:
        for m in re.finditer(r"(?<![\w./-])orchardgen((?: [a-z][a-z0-9-]*){1,2})", code_of(page.read_text())):
            out.add((page.name, tuple(m.group(1).split())))
    return sorted(out)


def resolve(words):
    from orchardgen.cli import cli

    cmd, path = cli, []
    for w in words:
        if not isinstance(cmd, click.Group):
            break
        sub = cmd.get_command(None, w)
        if sub is None:
            return None, path
        cmd, path = sub, path + [w]
    return cmd, path


@pytest.mark.parametrize("page, words", quoted_commands())
def test_every_quoted_command_exists_and_its_help_runs(page, words, cli):
    cmd, path = resolve(words)
    assert cmd is not None and not isinstance(cmd, click.Group) or (cmd is not None and len(words) == len(path)), \
        f"{page}: `orchardgen {' '.join(words)}` is not a command"
    res = cli(*path, "--help")
    assert res.exit_code == 0, res.output


def test_every_quoted_repository_path_exists():
    missing = []
    for page in PAGES:
        for span in re.findall(r"[\w.~/*<>{}-]+", code_of(page.read_text())):
            p = span.rstrip(".,:;)")
            if p.startswith(TOP) and not set(p) & set("*<>{}") and not (ROOT / p).exists():
                missing.append(f"{page.name}: {p}")
    assert missing == []


def test_cli_table_is_current():
    gen = runpy.run_path(str(ROOT / "tools" / "cli_doc.py"))
    assert (ROOT / "docs" / "cli.md").read_text() == gen["table"](), "docs/cli.md is stale: python tools/cli_doc.py"
