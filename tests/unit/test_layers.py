"""The layering, read off the source with ``ast`` (every import statement, function-level ones included,
and ``importlib.import_module("...")`` with a literal name):

* the core (every module under orchardgen/ outside render/, learn/, train/, refine/, selfsup/, commands/, study/
  and cli.py) imports neither bpy nor torch, transformers, peft, nor orchardgen.render, .learn, .train, .refine,
  .selfsup, .commands or .study (the study calls every stage, as the commands do);
* render/ never imports torch (or transformers, peft); the torch stages learn/ (the training skeleton), train/,
  refine/ and selfsup/ never import bpy (or orchardgen.render); learn/ imports none of the stages it serves.
* the sub-packages of orchardgen (calib/, dataset/, depth/, ...) import each other without a cycle.
"""

import ast
from pathlib import Path

import pytest

from tests.helpers import ROOT

PKG = ROOT / "orchardgen"
UPPER = ("render", "learn", "train", "refine", "selfsup", "commands", "study")
TORCH = ("torch", "transformers", "peft")
CORE_BANNED = ("bpy", *TORCH, *(f"orchardgen.{p}" for p in UPPER))
RULES = {"render": TORCH, **{k: ("bpy", "orchardgen.render") for k in ("train", "refine", "selfsup")},
         "learn": ("bpy", "orchardgen.render", "orchardgen.train", "orchardgen.refine", "orchardgen.selfsup")}


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path, root: Path = ROOT) -> list[tuple[int, str]]:
    """(line, absolute module name) of everything the file imports; ``from a import b`` gives a.b as well."""
    tree = ast.parse(path.read_text(), filename=str(path))
    me = module_name(path, root)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module
            out.append((node.lineno, mod))
            out += [(node.lineno, f"{mod}.{a.name}") for a in node.names if a.name != "*"]
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            out.append((node.lineno, node.args[0].value))
    return out


def hits(name: str, banned) -> bool:
    return any(name == b or name.startswith(b + ".") for b in banned)


def layer(path: Path) -> str:
    rel = path.relative_to(PKG)
    if rel.parts[0] in UPPER:
        return rel.parts[0]
    return "cli" if rel.as_posix() == "cli.py" else "core"


def violations(paths, banned_for) -> list[str]:
    out = []
    for p in paths:
        banned = banned_for(p)
        for line, name in imports(p):
            if hits(name, banned):
                out.append(f"{p.relative_to(ROOT)}:{line}: imports {name}")
    return sorted(set(out))


ALL = sorted(PKG.rglob("*.py"))


def test_the_scan_sees_every_kind_of_import(tmp_path):
    pkg = tmp_path / "orchardgen" / "dataset"
    pkg.mkdir(parents=True)
    f = pkg / "x.py"
    f.write_text("import os\nfrom .. import render\n\ndef g():\n    import torch.nn\n    from ..train import loop\n"
                 "    importlib.import_module('orchardgen.refine.models')\n")
    names = [n for _, n in imports(f, tmp_path)]
    for want in ("orchardgen.render", "torch.nn", "orchardgen.train.loop", "orchardgen.refine.models"):
        assert any(hits(n, (want,)) for n in names), (want, names)
    assert not any(hits(n, CORE_BANNED) for n in ["os", "orchardgen.dataset", "orchardgen.trees.model"])


def test_there_is_a_core_and_every_layer():
    layers = {layer(p) for p in ALL}
    assert {"core", "cli", *UPPER} <= layers
    assert sum(layer(p) == "core" for p in ALL) > 20


def test_core_imports_no_upper_layer():
    bad = violations([p for p in ALL if layer(p) == "core"], lambda p: CORE_BANNED)
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("name", sorted(RULES))
def test_stage_imports(name):
    bad = violations([p for p in ALL if layer(p) == name], lambda p: RULES[name])
    assert not bad, "\n".join(bad)


def package_graph(paths=ALL, pkg: Path = PKG) -> dict[str, dict[str, str]]:
    """sub-package → {sub-package it imports: the first ``file:line`` that does}, for orchardgen's
    sub-packages (the folders under orchardgen/; modules at the top, like cli.py, are not packages)."""
    packages = {p.name for p in pkg.iterdir() if p.is_dir() and (p / "__init__.py").is_file()}
    out: dict[str, dict[str, str]] = {name: {} for name in packages}
    for p in paths:
        rel = p.relative_to(pkg).parts
        if len(rel) < 2 or rel[0] not in packages:
            continue
        for line, name in imports(p, pkg.parent):
            parts = name.split(".")
            if len(parts) > 1 and parts[0] == pkg.name and parts[1] in packages and parts[1] != rel[0]:
                out[rel[0]].setdefault(parts[1], f"{p.relative_to(pkg.parent)}:{line}")
    return out


def cycle(graph: dict[str, dict[str, str]]) -> list[str] | None:
    """One import cycle of the graph (its packages, the first again at the end), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(v):
        state[v] = 1
        path.append(v)
        for w in sorted(graph.get(v, {})):
            if state.get(w) == 1:
                return path[path.index(w):] + [w]
            if w not in state and (found := visit(w)):
                return found
        state[v] = 2
        path.pop()
        return None

    for v in sorted(graph):
        if v not in state and (found := visit(v)):
            return found
    return None


def test_the_cycle_check_finds_a_cycle(tmp_path):
    pkg = tmp_path / "orchardgen"
    for name, body in (("a", "from orchardgen.b import x\n"), ("b", "def f():\n    from orchardgen.c import y\n"),
                       ("c", "import orchardgen.a.z\n"), ("d", "from orchardgen import a\n")):
        (pkg / name).mkdir(parents=True)
        (pkg / name / "__init__.py").write_text("")
        (pkg / name / "m.py").write_text(body)
    graph = package_graph(sorted(pkg.rglob("*.py")), pkg)
    assert graph["d"] == {"a": "orchardgen/d/m.py:1"}
    assert cycle(graph) == ["a", "b", "c", "a"]
    (pkg / "c" / "m.py").write_text("import json\n")
    assert cycle(package_graph(sorted(pkg.rglob("*.py")), pkg)) is None


def test_no_import_cycle_between_packages():
    graph = package_graph()
    found = cycle(graph)
    assert found is None, "import cycle: " + " -> ".join(
        f"{a} ({graph[a][b]})" for a, b in zip(found, found[1:])) + f" -> {found[-1]}"
