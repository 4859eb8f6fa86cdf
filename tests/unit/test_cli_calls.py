"""Every command line the repository's Python spells out names a command that exists, with options that command
has: the calls of the tests (``run_process(...)``, ``cli(...)``), the benches and the tools are read as source
(no process, nothing run), so a renamed command or option cannot linger in a test that seldom runs."""

import ast
from pathlib import Path

import click

from orchardgen.cli import cli as ROOT_GROUP

REPO = Path(__file__).resolve().parent
while not (REPO / "pyproject.toml").is_file():
    REPO = REPO.parent
#: Functions that take an orchardgen command line as their leading positional arguments.
CALLERS = {"run_process", "cli", "run_cli", "_cli"}


def _literal(node):
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return node.value
    return None


def _calls(path: Path):
    """(line, [leading string literals]) of each call of a CALLERS function in ``path``."""
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else None
        if name not in CALLERS or not node.args:
            continue
        words = []
        for a in node.args:
            s = _literal(a)
            if s is None:
                words.append(None)  # a command chosen at run time: the scan checks what comes before it
                break
            words.append(s)
        literals = [s for s in map(_literal, node.args) if s is not None]
        if "--" in literals:  # what follows `--` is another command line (cluster submit -- COMMAND)
            literals = literals[:literals.index("--")]
        if words and words[0] is not None:
            yield node.lineno, words, [s for s in literals if s.startswith("--")]


def resolve(words: list[str], options: list[str]) -> str | None:
    """None when ``words`` (a command line's leading literals) name a command and ``options`` are its own; else
    what is wrong."""
    cmd, path = ROOT_GROUP, []
    for w in words:
        if w is None and isinstance(cmd, click.Group):
            return None  # the verb is a variable
        if w is None or not isinstance(cmd, click.Group) or w.startswith("-"):
            break
        sub = cmd.get_command(None, w)
        if sub is None:
            return f"`orchardgen {' '.join(path + [w])}`: no such command"
        cmd, path = sub, path + [w]
    if isinstance(cmd, click.Group):
        return None if not path or set(options) <= {"--help"} else f"`orchardgen {' '.join(path)}` is a group"
    known = {o for p in cmd.params for o in (*p.opts, *p.secondary_opts)} | {"--help", "-h"}
    unknown = [o.split("=")[0] for o in options if o.split("=")[0] not in known]
    return f"`orchardgen {' '.join(path)}` has no option {unknown[0]}" if unknown else None


def _sources():
    for folder in ("tests", "bench", "tools"):
        yield from sorted((REPO / folder).rglob("*.py"))


def test_every_command_line_in_the_code_names_a_real_command_and_its_options():
    bad, seen = [], 0
    for path in _sources():
        for line, words, options in _calls(path):
            seen += 1
            why = resolve(words, options)
            if why:
                bad.append(f"{path.relative_to(REPO)}:{line}: {why}")
    assert seen > 100  # the tests call the CLI in hundreds of places: the scan finds them
    assert not bad, "\n".join(bad)


def test_the_checker_finds_an_old_command_and_a_stale_option():
    assert resolve(["dataset", "info"], []) is None
    assert "no such command" in resolve(["train"], ["--data"])
    assert "no such command" in resolve(["dataset", "sensors"], [])
    assert "has no option --data" in resolve(["dataset", "info"], ["--data"])
    assert "is a group" in resolve(["dataset"], ["--out"])
