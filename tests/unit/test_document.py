"""The typed stage documents' base (orchardgen.document): round trip, refusals naming file and key."""

import dataclasses
import json

import pytest

from orchardgen.document import Document
from orchardgen.errors import InputError


@dataclasses.dataclass
class Inner(Document):
    a: int
    b: float | None = None


@dataclasses.dataclass
class Outer(Document):
    SCHEMA = "orchardgen.test-outer/2"
    name: str
    values: list[float]
    inner: Inner
    by_key: dict[str, Inner] = dataclasses.field(default_factory=dict)
    free: dict = dataclasses.field(default_factory=dict)


def sample():
    return Outer("x", [1.0, 2.5], Inner(3, None), {"k": Inner(1, 0.5)}, {"any": [1, "two"]})


def test_round_trip(tmp_path):
    p = sample().write(tmp_path / "o.json")
    doc = json.loads(p.read_text())
    assert doc["schema"] == "orchardgen.test-outer/2"
    assert Outer.read(p) == sample()


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.pop("values"), "o.json: values: missing"),
    (lambda d: d.update(valuez=d.pop("values")), "o.json: valuez: unknown key"),
    (lambda d: d.update(schema="orchardgen.test-outer/1"), "o.json: schema: expected 'orchardgen.test-outer/2'"),
    (lambda d: d["inner"].update(a="3"), "o.json: inner.a: must be an integer"),
    (lambda d: d["by_key"]["k"].pop("a"), "o.json: by_key.k.a: missing"),
    (lambda d: d["values"].__setitem__(1, True), "o.json: values[1]: must be a number"),
])
def test_refusals_name_the_file_and_key(tmp_path, edit, message):
    p = sample().write(tmp_path / "o.json")
    doc = json.loads(p.read_text())
    edit(doc)
    p.write_text(json.dumps(doc))
    with pytest.raises(InputError) as e:
        Outer.read(p)
    assert message in str(e.value)
    assert "\n" not in str(e.value)


def test_non_finite_refused_naming_the_field(tmp_path):
    bad = sample()
    bad.by_key["k"].b = float("nan")
    with pytest.raises(InputError, match=r"o\.json: by_key\.k\.b: nan is not a finite number"):
        bad.write(tmp_path / "o.json")
    assert not (tmp_path / "o.json").exists()
