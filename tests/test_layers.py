"""The layering, read off the source with ``ast`` (every import statement, function-level ones included,
and ``importlib.import_module("...")`` with a literal name):

* the core (every module under orchardgen/ outside render/, train/, refine/, selfsup/, commands/, study/ and
  cli.py) imports neither bpy nor torch, transformers, peft, nor orchardgen.render, .train, .refine, .selfsup,
  .commands or .study (the study calls every stage, as the commands do);
* render/ never imports torch (or transformers, peft); the torch stages train/, refine/ and selfsup/ never
  import bpy (or orchardgen.render).
"""

import ast
from pathlib import Path

import pytest

from tests.conftest import ROOT

PKG = ROOT / "orchardgen"
UPPER = ("render", "train", "refine", "selfsup", "commands", "study")
TORCH = ("torch", "transformers", "peft")
CORE_BANNED = ("bpy", *TORCH, *(f"orchardgen.{p}" for p in UPPER))
RULES = {"render": TORCH, **{k: ("bpy", "orchardgen.render") for k in ("train", "refine", "selfsup")}}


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
