"""One CLI boundary (issue 15): bad inputs and refusals of the file system or the machine end in one line
``orchardgen: error: <file or option>: <what>`` and exit status 2, through the real CLI; a bug keeps its
traceback.

Here: the tests of it that start no process and render nothing; the rest is in tests/e2e/test_cli_errors.py.
"""


import pytest

from orchardgen.errors import InputError
from tests.helpers import TINY


def test_npy_header_is_bounded_before_allocating(tmp_path):
    from numpy.lib import format as npformat

    from orchardgen.depth.importers import read_map as read_prediction_file

    p = tmp_path / "huge.npy"
    with open(p, "wb") as fh:  # a header that claims 10^10 float32 values, and 16 bytes of data
        npformat.write_array_header_1_0(fh, {"descr": "<f4", "fortran_order": False, "shape": (100000, 100000)})
        fh.write(b"\0" * 16)
    with pytest.raises(InputError, match="more than"):
        read_prediction_file(p, None)
    with open(p, "wb") as fh:
        npformat.write_array_header_1_0(fh, {"descr": "<f4", "fortran_order": False, "shape": (100, 100)})
        fh.write(b"\0" * 16)
    with pytest.raises(InputError, match="truncated"):
        read_prediction_file(p, None)


def test_a_bug_keeps_its_traceback(cli, monkeypatch):
    from orchardgen.trees import model

    def broken(path):
        return 1 / 0

    monkeypatch.setattr(model, "load", broken)
    with pytest.raises(ZeroDivisionError):
        cli("trees", "info", TINY)
    # A RecursionError that is not the JSON/TOML parser's is a bug too.
    from orchardgen.errors import describe

    def recurse(n):
        return recurse(n + 1)

    try:
        recurse(0)
    except RecursionError as exc:
        assert describe(exc) is None
    assert describe(RuntimeError("something else broke")) is None
    assert describe(KeyError("x")) is None


@pytest.mark.parametrize("args, needle", [
    (("dataset", "export"), "DATA: missing: the argument is required (see `orchardgen dataset export --help`)"),
    (("dataset", "export", "x"), "--out: missing: the option is required (see `orchardgen dataset export --help`)"),
    (("dataset", "info"), "DATA: missing: the argument is required"),
    (("dataset", "build", "datasets/default.toml"), "--out: missing: the option is required"),
    (("trees", "generate", "--arch", "nope"), "--arch: 'nope' is not one of 'envy', 'ufo', 'tiny'"),
])
def test_missing_and_bad_options_name_themselves(cli, args, needle):
    res = cli(*args)
    assert res.exit_code == 2
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("orchardgen: error: ")]
    assert len(lines) == 1 and needle in lines[0], res.stderr
