"""The shipped configuration files against their dataclasses, and the generic reader (orchardgen.config)."""

import json
import math
import re
import tomllib
from dataclasses import dataclass

import pytest

from orchardgen import config
from orchardgen.config import REQUIRED, Table, fill, opt
from orchardgen.errors import InputError
from tests.helpers import ROOT

# The commented files: every key they set, or document as `# key = value`, must be a dataclass field with
# that default, unless the line's comment says `default` (a deliberate example value).
DOCUMENTED = [ROOT / "blender_scenes" / "default.toml", *sorted((ROOT / "configs").glob("*.toml"))]
EXAMPLES = ("camera_sets.",)  # tables of user data, not defaults (shot generators have required keys)


def _loader(schema: str):
    from orchardgen.refine import config as refine_config
    from orchardgen.scene import recipe as scene_recipe
    from orchardgen.selfsup import config as selfsup_config
    from orchardgen.train import config as train_config

    return {
        "orchardgen.scene/1": (scene_recipe.load, scene_recipe.SceneRecipe),
        "orchardgen.train/1": (train_config.load, train_config.TrainConfig),
        "orchardgen.refine/1": (lambda p: refine_config.load(p, pred="p"), refine_config.RefineConfig),
        "orchardgen.selfsup/1": (selfsup_config.load, selfsup_config.SelfsupConfig),
    }[schema]


def _read(path, monkeypatch):
    """Load ``path`` with its loader; returns the root Table (with the defaults the reader had per key)."""
    tables = []
    real = Table.load.__func__

    def load(cls, p):
        t = real(cls, p)
        tables.append(t)
        return t

    monkeypatch.setattr(Table, "load", classmethod(load))
    schema = tomllib.loads(path.read_text())["schema"]
    loader, cls = _loader(schema)
    loader(path)
    monkeypatch.undo()
    return tables[0], cls


_HEADER = re.compile(r"^\s*\[+\s*([^\]]+?)\s*\]+")
_KEY = re.compile(r"^\s*(#\s*)?([A-Za-z0-9_]+)\s*=\s*(.*)$")


def _lines(path):
    """(full key, value, comment, commented_out) of every `key = value` line, commented-out ones too."""
    out = []
    table = ""
    for line in path.read_text().splitlines():
        m = _HEADER.match(line)
        if m:
            table = m.group(1) + "."
            continue
        m = _KEY.match(line)
        if not m:
            continue
        rest = m.group(3)
        for cut in [i for i, c in enumerate(rest) if c == "#"] + [len(rest)]:
            try:  # the value ends where it parses (a '#' may sit inside a string)
                value = tomllib.loads(f"v = {rest[:cut]}")["v"]
                break
            except tomllib.TOMLDecodeError:
                continue
        else:
            if m.group(1):
                continue  # prose in a comment
            raise AssertionError(f"{path}: cannot parse {line!r}")
        out.append((table + m.group(2), value, rest[cut:], bool(m.group(1))))
    return out


def _same(a, b) -> bool:
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    return a == b


@pytest.mark.parametrize("path", DOCUMENTED, ids=lambda p: p.name)
def test_every_documented_key_has_the_stated_default(path, monkeypatch):
    root, cls = _read(path, monkeypatch)
    defaults = {t.key(k): d for t in root.walk() for k, d in t.defaults.items()}
    lines = _lines(path)
    problems = []
    for key, value, comment, commented in lines:
        if key == "schema" or key.startswith(EXAMPLES):
            continue
        if key not in defaults:
            problems.append(f"{key}: not a field read with a default")
            continue
        if "default" in comment:
            continue  # deliberately not the default, and says so
        if defaults[key] is config.MISSING or not _same(value, defaults[key]):
            problems.append(f"{key} = {value!r}, but the default is {defaults[key]!r}")
    # ... and every field read from a file is documented there.
    given = {k for k, *_ in lines}
    problems += [f"{key}: not documented" for key, _, _ in config.documented(cls) if key not in given]
    assert not problems, f"{path.name}: " + "; ".join(problems)


def test_default_toml_names_every_shot_key():
    from orchardgen.scene.recipe import SHOT_KEYS

    text = (ROOT / "blender_scenes" / "default.toml").read_text()
    missing = {k for keys, _ in SHOT_KEYS.values() for k in keys if not re.search(rf"\b{k}\b", text)}
    assert not missing


# ---------------------------------------------------------------------- one-line errors for every key


def _emit(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_emit(x) for x in v) + "]"
    return "{" + ", ".join(f"{json.dumps(k)} = {_emit(x)}" for k, x in v.items()) + "}"


def _leaves(d, path=()):
    for k, v in d.items():
        if isinstance(v, dict):
            yield path + (k,), v
            yield from _leaves(v, path + (k,))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for i, x in enumerate(v):
                yield from _leaves(x, path + (k, i))
        else:
            yield path + (k,), v


def _set(d, path, v):
    d = json.loads(json.dumps(d))
    x = d
    for p in path[:-1]:
        x = x[p]
    x[path[-1]] = v
    return d


def _name(path) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
    return out


def _cases():
    for f in DOCUMENTED:
        doc = tomllib.loads(f.read_text())
        for path, v in _leaves(doc):
            if path == ("schema",):
                continue
            key = _name(path)
            if isinstance(v, dict):
                yield f, key, _set(doc, path, 1), f"{key}: must be a table, got 1"
                named = key == "camera_sets"  # its keys are names of camera sets, each a table
                yield (f, key + ".bogus", _set(doc, path + ("bogus",), 1),
                       f"{key}.bogus: " + ("must be a table, got 1" if named else "unknown key"))
                continue
            wrong = 1 if isinstance(v, str) else "x"
            yield f, key, _set(doc, path, wrong), f"{key}"
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                yield f, key, _set(doc, path, float("nan")), f"{key}"
        yield f, "bogus", {**doc, "bogus": 1}, "bogus: unknown key"


@pytest.mark.parametrize("src,key,doc,fragment", list(_cases()), ids=lambda x: x if isinstance(x, str) else None)
def test_bad_keys_are_one_line_naming_file_and_key(tmp_path, src, key, doc, fragment):
    p = tmp_path / src.name
    p.write_text("".join(f"{json.dumps(k)} = {_emit(v)}\n" for k, v in doc.items()))
    loader, _ = _loader(doc["schema"])
    with pytest.raises(InputError) as exc:
        loader(p)
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith(f"{p}: {fragment}"), msg


@pytest.mark.parametrize("schema", ["orchardgen.scene/1", "orchardgen.train/1", "orchardgen.refine/1"])
def test_wrong_schema_names_the_file(tmp_path, schema):
    p = tmp_path / "x.toml"
    p.write_text('schema = "orchardgen.nope/1"\n')
    with pytest.raises(InputError, match=rf"^{re.escape(str(p))}: schema: expected '{schema}', got "):
        _loader(schema)[0](p)


# ---------------------------------------------------------------------- the generic reader


@dataclass(frozen=True)
class Inner:
    size: float = opt(1.0, lo=0, lo_open=True)
    kind: str = opt("a", choices=("a", "b"))


@dataclass(frozen=True)
class Item:
    n: int = opt(lo=1, hi=9)
    tag: str | None = opt(None)


@dataclass(frozen=True)
class Outer:
    count: int = opt(3, lo=0, hi=10)
    ratio: float = opt(0.5, lo=0, hi=1)
    on: bool = opt(True)
    shape: tuple[int, int] = opt((4, 3), lo=1, hi=100, form="[width, height], integers from 1 to 100")
    xs: tuple[float, ...] = opt((), lo=-1, hi=1, min_len=1)
    names: list[str] = opt([], choices=("p", "q"))
    points: tuple[tuple[float, float, float], ...] = opt(())
    limit: float | None = opt(None, lo=0)
    inner: Inner = opt(factory=Inner)
    items: tuple[Item, ...] = opt(())
    named: dict[str, Inner] = opt(factory=dict)
    flat: int = opt(7, section="sec", key="value")
    hidden: str = opt("h", toml=False)

    def config_check(self, t):
        if self.count == 0 and self.on:
            t.fail("count", "must not be 0 while on")


def _fill(text, tmp_path, **kw):
    p = tmp_path / "t.toml"
    p.write_text(text)
    t = Table.load(p)
    out = fill(Outer, t, **kw)
    t.done()
    return out


def test_fill_reads_every_kind_of_field(tmp_path):
    o = _fill("""count = 5
ratio = 1
shape = [16, 9]
xs = [0.5, -1]
names = ["q"]
points = [[1, 2, 3], [4, 5, 6.5]]
limit = 2
[inner]
kind = "b"
[[items]]
n = 2
[[items]]
n = 3
tag = "t"
[named.one]
size = 2.0
[named.two]
[sec]
value = 9
""", tmp_path)
    assert o.count == 5 and o.ratio == 1.0 and isinstance(o.ratio, float) and o.shape == (16, 9)
    assert o.xs == (0.5, -1.0) and o.names == ["q"] and o.points == ((1.0, 2.0, 3.0), (4.0, 5.0, 6.5))
    assert o.limit == 2.0 and o.inner == Inner(1.0, "b") and o.items == (Item(2), Item(3, "t"))
    assert o.named == {"one": Inner(2.0), "two": Inner()} and o.flat == 9 and o.hidden == "h"
    d = _fill("", tmp_path)
    assert d == Outer() and d.limit is None and d.items == () and d.names == []


@pytest.mark.parametrize("text,message", [
    ("count = 11", "count: must be an integer <= 10, got 11"),
    ("count = -1", "count: must be an integer >= 0, got -1"),
    ("count = 1.5", "count: must be an integer, got 1.5"),
    ("count = true", "count: must be an integer, got true"),
    ("count = 0", "count: must not be 0 while on"),
    ("ratio = 1.5", "ratio: must be <= 1, got 1.5"),
    ("ratio = nan", "ratio: must be finite, got nan"),
    ("ratio = \"x\"", "ratio: must be a number, got 'x'"),
    ("on = 1", "on: must be true or false, got 1"),
    ("shape = [16]", "shape: must be [width, height], integers from 1 to 100, got [16]"),
    ("shape = [16, 900]", "shape: must be [width, height], integers from 1 to 100, got [16, 900]"),
    ("xs = []", "xs: must have at least 1 value"),
    ("xs = 1", "xs: must be an array of numbers, got 1"),
    ("xs = [0, 2]", "xs[1]: must be <= 1, got 2"),
    ("names = [\"r\"]", "names[0]: must be one of p, q, got 'r'"),
    ("names = [1]", "names: must be an array of strings, got [1]"),
    ("points = [[1, 2]]", "points[0]: must have 3 values, got 2"),
    ("points = [[1, 2, \"z\"]]", "points[0][2]: must be a number, got 'z'"),
    ("limit = -1", "limit: must be >= 0, got -1"),
    ("inner = 3", "inner: must be a table, got 3"),
    ("[inner]\nsize = 0", "inner.size: must be > 0, got 0"),
    ("[inner]\nkind = \"c\"", "inner.kind: must be one of a, b, got 'c'"),
    ("[inner]\ncolour = 1", "inner.colour: unknown key"),
    ("[[items]]\ntag = \"x\"", "items[0].n: missing"),
    ("[[items]]\nn = 10", "items[0].n: must be an integer <= 9, got 10"),
    ("items = 1", "items: must be an array of tables ([[...]])"),
    ("[named.one]\nsize = -2", "named.one.size: must be > 0, got -2"),
    ("[sec]\nvalue = \"v\"", "sec.value: must be an integer, got 'v'"),
    ("flat = 1", "flat: unknown key"),
    ("hidden = \"x\"", "hidden: unknown key"),
    ("count = [", "not valid TOML"),
])
def test_fill_errors_are_one_line_naming_the_key(tmp_path, text, message):
    with pytest.raises(InputError) as exc:
        _fill(text + "\n", tmp_path)
    assert str(exc.value) == f"{tmp_path / 't.toml'}: {message}" or (
        message == "not valid TOML" and "not valid TOML" in str(exc.value)), str(exc.value)


def test_fill_defaults_base_only_and_values(tmp_path):
    o = _fill("", tmp_path, defaults={"count": 9}, hidden="given")
    assert o.count == 9 and o.hidden == "given"
    with pytest.raises(InputError, match=r"t.toml: count: missing$"):
        _fill("", tmp_path, defaults={"count": REQUIRED})
    base = Outer(ratio=0.25)
    assert _fill("count = 1", tmp_path, base=base) == Outer(count=1, ratio=0.25)
    with pytest.raises(InputError, match="ratio: unknown key"):
        _fill("ratio = 0.1", tmp_path, only=("count",))
    with pytest.raises(InputError, match=r"t.toml: not valid TOML"):
        _fill("x = " + "[" * 100000 + "]" * 100000, tmp_path)


def test_override_checks_command_line_values():
    o = Outer()
    assert config.override(o, {"count": ("--count", 4), "ratio": ("--ratio", None)}) == Outer(count=4)
    for value, message in [(float("nan"), "--ratio: must be finite, got nan"), (-1.0, "--ratio: must be >= 0, got -1.0")]:
        with pytest.raises(InputError) as exc:
            config.override(o, {"ratio": ("--ratio", value)})
        assert str(exc.value) == message
    assert config.choices_of(Inner, "kind") == ("a", "b")


# ---------------------------------------------------------------------- the files' users


