"""The test layout shows the cost (a static check of the sources): no test file imports another (shared code is
in tests/helpers), conftest.py files hold only fixtures and hooks, and nothing in tests/unit renders or starts a
process: no bpy, no subprocess, no `run_process` or `render_jobs`, no fixture that renders."""

import ast
from pathlib import Path

import pytest

from tests.helpers import ROOT

TESTS = ROOT / "tests"
FOLDERS = ("unit", "render", "e2e")
# what starts a process or Blender, by the name a source uses for it
PROCESS_MODULES = {"bpy", "subprocess", "multiprocessing", "tests.helpers.render", "tests.helpers.slurm",
                   "orchardgen.scene.run", "tools.slurm_local"}
# (orchardgen.parallel.Workers starts spawned processes: the audit hooks of a traced run do not see those)
PROCESS_NAMES = {"run_process", "render_jobs", "run_job", "build_local", "Popen", "ProcessPoolExecutor", "Workers",
                 "slurm_local"}
OS_CALLS = {"system", "popen", "fork", "forkpty", "posix_spawn", "posix_spawnp", "execv", "execve", "execvp",
            "execvpe", "spawnv", "spawnvp"}


def _parse(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), str(path))


def _imports(tree: ast.AST) -> set[str]:
    """Every module an import names, and module.name for each name a from-import takes ('.' for a relative one)."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            mod = "." * node.level + (node.module or "")
            out |= {mod} | {f"{mod}.{a.name}" for a in node.names}
    return out


def imports_of_test_modules(tree: ast.AST) -> list[str]:
    """The imports of a test module that reach another test module (or conftest) instead of tests/helpers."""
    bad = []
    for mod in sorted(_imports(tree)):
        parts = mod.split(".")
        if mod.startswith("."):
            bad.append(mod)
        elif any(p.startswith("test_") or p == "conftest" for p in parts):
            bad.append(mod)
        elif parts[0] == "tests" and len(parts) > 1 and parts[1] != "helpers":
            bad.append(mod)
    return bad


def _is_fixture(fn: ast.AST) -> bool:
    for d in getattr(fn, "decorator_list", []):
        d = d.func if isinstance(d, ast.Call) else d
        if ast.unparse(d) in ("pytest.fixture", "fixture"):
            return True
    return False


def _functions(tree: ast.Module):
    return [n for n in tree.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]


def _names(node: ast.AST) -> set[str]:
    """The names a source uses: bare names, attribute names, and os.<call> for the os calls that start processes."""
    return {n.id for n in ast.walk(node) if isinstance(n, ast.Name)} | \
           {n.attr for n in ast.walk(node) if isinstance(n, ast.Attribute)} | \
           {f"os.{n.attr}" for n in ast.walk(node) if isinstance(n, ast.Attribute) and n.attr in OS_CALLS
            and isinstance(n.value, ast.Name) and n.value.id == "os"}


def _starts_processes(node: ast.AST) -> set[str]:
    """What in a source starts a process or Blender: the names it uses and the modules it imports."""
    names = _names(node) & (PROCESS_NAMES | {f"os.{c}" for c in OS_CALLS})
    return names | {m for m in _imports(node) if any(m == p or m.startswith(p + ".") for p in PROCESS_MODULES)}


def rendering_fixtures(trees: list[ast.Module]) -> set[str]:
    """The fixtures (of the given modules) that start a process or take a fixture that does."""
    fixtures = {fn.name: fn for t in trees for fn in _functions(t) if _is_fixture(fn)}
    found = {name for name, fn in fixtures.items() if _starts_processes(fn)}
    while True:
        more = {name for name, fn in fixtures.items() if {a.arg for a in fn.args.args} & found} - found
        if not more:
            return found
        found |= more


def _test_sources():
    return sorted(p for p in TESTS.rglob("*.py") if "helpers" not in p.relative_to(TESTS).parts)


def test_every_test_lives_in_a_folder_of_its_kind():
    loose = [p.name for p in TESTS.glob("test_*.py")]
    assert loose == []
    assert sorted(p.parent.name for p in TESTS.glob("*/test_*.py") if p.parent.name not in FOLDERS) == []


def test_no_test_file_imports_another():
    bad = {str(p.relative_to(TESTS)): imports_of_test_modules(_parse(p)) for p in _test_sources()}
    assert {k: v for k, v in bad.items() if v} == {}


def test_conftest_files_hold_only_fixtures_and_hooks():
    bad = []
    for p in TESTS.rglob("conftest.py"):
        for node in _parse(p).body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if not (_is_fixture(node) or node.name.startswith("pytest_")):
                    bad.append(f"{p.relative_to(TESTS)}:{node.name}")
            elif isinstance(node, ast.ClassDef):
                bad.append(f"{p.relative_to(TESTS)}:{node.name}")
    assert bad == []


def _parametrized(fn: ast.AST) -> set[str]:
    """The argument names a function's @pytest.mark.parametrize decorators give (not fixtures)."""
    out = set()
    for d in getattr(fn, "decorator_list", []):
        if isinstance(d, ast.Call) and ast.unparse(d.func).endswith("parametrize") and d.args:
            first = d.args[0]
            if isinstance(first, ast.Constant) and isinstance(first.value, str):
                out |= {x.strip() for x in first.value.split(",")}
    return out


def test_unit_tests_render_nothing_and_start_no_process():
    visible = [_parse(p) for p in (TESTS / "conftest.py", TESTS / "unit" / "conftest.py") if p.is_file()]
    rendering = rendering_fixtures(visible)
    assert {"ref", "seq"} <= rendering  # the check sees the session renders
    bad = {}
    for p in sorted((TESTS / "unit").rglob("*.py")):
        tree = _parse(p)
        local = rendering | rendering_fixtures(visible + [tree])
        found = _starts_processes(tree)
        for fn in _functions(tree):
            found |= {f"fixture {a.arg}" for a in fn.args.args if a.arg in local - _parametrized(fn)}
        if found:
            bad[p.name] = sorted(found)
    assert bad == {}


@pytest.mark.parametrize("source, expected", [
    ("from tests.test_columns import make_dataset", ["tests.test_columns", "tests.test_columns.make_dataset"]),
    ("from tests import slurm_cluster", ["tests.slurm_cluster"]),
    ("import conftest", ["conftest"]),
    ("from .test_x import y", [".test_x", ".test_x.y"]),
    ("from tests.helpers.shards import make_dataset\nimport numpy", []),
])
def test_the_import_check_names_what_reaches_a_test_module(source, expected):
    assert imports_of_test_modules(ast.parse(source)) == expected


def test_the_process_check_sees_processes_and_rendering_fixtures():
    tree = ast.parse("import pytest\n@pytest.fixture\ndef rendered(tmp_path):\n    return render_jobs(tmp_path, 'r')\n"
                     "@pytest.fixture\ndef packed(rendered):\n    return rendered\n@pytest.fixture\ndef plain():\n"
                     "    return 1\n")
    assert rendering_fixtures([tree]) == {"rendered", "packed"}
    assert _parametrized(ast.parse("@pytest.mark.parametrize('ref, n', [(1, 2)])\ndef test_x(ref, n):\n    pass").body[0]) \
           == {"ref", "n"}
    assert _starts_processes(ast.parse("import subprocess as sp\nsp.run(['ls'])")) == {"subprocess"}
    assert _starts_processes(ast.parse("def f():\n    import bpy")) == {"bpy"}
    assert _starts_processes(ast.parse("from tests.helpers import run_process\nrun_process('x')")) == \
           {"run_process"}
    assert _starts_processes(ast.parse("import os\nos.fork()")) == {"os.fork"}
    assert _starts_processes(ast.parse("import numpy as np, platform\nnp.zeros(3)\nplatform.system()")) == set()


def test_the_blender_marker_hook_knows_every_fixture_that_renders():
    """tests/conftest.py marks `blender` every test that takes one of RENDERING: the fixtures of all conftest.py
    files that start a process, but for the SLURM cluster itself (its daemons are no render)."""
    conftest = _parse(TESTS / "conftest.py")
    listed = next(ast.literal_eval(n.value) for n in conftest.body if isinstance(n, ast.Assign)
                  and any(isinstance(t, ast.Name) and t.id == "RENDERING" for t in n.targets))
    found = rendering_fixtures([_parse(p) for p in TESTS.rglob("conftest.py")])
    assert found - {"slurm_cluster"} == listed
