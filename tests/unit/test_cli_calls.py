"""Every command line the repository's Python spells out names a command that exists, with options that command
has: the calls of the tests (``run_process(...)``, ``cli(...)``, ``CliRunner().invoke(cli, [...])``), the benches and the tools are read as source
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


def _loop_values(tree) -> dict[str, set[str]]:
    """Names bound by ``for NAME in ("a", "b")`` to string literals only: the verbs a loop tries in turn."""
    out: dict[str, set[str]] = {}
    for node in ast.walk(tree):
        if isinstance(node, (ast.For, ast.comprehension)) and isinstance(node.target, ast.Name) \
                and isinstance(node.iter, (ast.Tuple, ast.List)):
            values = [_literal(e) for e in node.iter.elts]
            if values and None not in values:
                out.setdefault(node.target.id, set()).update(values)
    return out


def _calls(path: Path):
    """(line, [leading string literals], [literal options]) of each call of a CALLERS function in ``path``; a
    loop variable over string literals stands for each of its values, any other variable for None."""
    tree = ast.parse(path.read_text(), str(path))
    seen = set()
    scopes = [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]
    for scope in sorted(scopes, key=lambda n: n.end_lineno - n.lineno):  # innermost function first
        loops = _loop_values(scope)
        for line, words, options in _raw_calls(scope):
            if line not in seen:
                seen.add(line)
                yield from _expand(line, words, options, loops)
    for line, words, options in _raw_calls(tree):  # calls outside any function
        if line not in seen:
            seen.add(line)
            yield from _expand(line, words, options, {})


def _expand(line, words, options, loops):
    """The last of ``words`` may be a variable (:class:`_Var`): a loop variable over literals stands for each of
    its values, anything else for None."""
    *head, last = words
    if not isinstance(last, _Var):
        yield line, words, options
        return
    for v in sorted(loops.get(last.name, ())) or [None]:
        yield line, head + [v], options


class _Var:
    """An argument that is not a string literal (``name``: the variable's, where it is one)."""

    def __init__(self, name=None):
        self.name = name


def _raw_calls(tree):
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else None
        args = node.args
        if name == "invoke" and len(args) >= 2 and isinstance(args[1], (ast.List, ast.Tuple)):
            args = args[1].elts  # CliRunner().invoke(cli, [...])
        elif name not in CALLERS or not args:
            continue
        words = []
        for a in args:
            s = _literal(a)
            if s is None:  # a loop variable's name, or another value chosen at run time
                words.append(_Var(a.id if isinstance(a, ast.Name) else None))
                break
            words.append(s)
        literals = [s for s in map(_literal, args) if s is not None]
        if "--" in literals:  # what follows `--` is another command line (cluster submit -- COMMAND)
            literals = literals[:literals.index("--")]
        if words and isinstance(words[0], str) and _literal(args[0]) is not None:
            yield (node.lineno, node.col_offset), words, [s for s in literals if s.startswith("--")]


def resolve(words: list[str], options: list[str]) -> str | None:
    """None when ``words`` (a command line's leading literals) name a command and ``options`` are its own; else
    what is wrong."""
    cmd, path = ROOT_GROUP, []
    for w in words:
        if w is None and isinstance(cmd, click.Group) and path:
            return f"`orchardgen {' '.join(path)}` is a group: its verb is not a literal or a loop over literals"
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
                bad.append(f"{path.relative_to(REPO)}:{line[0]}: {why}")
    assert seen > 100  # the tests call the CLI in hundreds of places: the scan finds them
    assert not bad, "\n".join(bad)


def test_the_checker_finds_an_old_command_and_a_stale_option():
    assert resolve(["dataset", "info"], []) is None
    assert "no such command" in resolve(["train"], ["--data"])
    assert "no such command" in resolve(["dataset", "sensors"], [])
    assert "has no option --data" in resolve(["dataset", "info"], ["--data"])
    assert "is a group" in resolve(["dataset"], ["--out"])
    assert "is a group" in resolve(["study", None], ["--out"])  # cli("study", recipe, ...): no verb
