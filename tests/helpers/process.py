"""What the tests check of a finished CLI process."""


def _one_line_error(res, *fragments):
    """Exit status 2 and one line on stderr, ``orchardgen: error: ...``, holding each of ``fragments``."""
    assert res.returncode == 2, res.stdout + res.stderr
    assert res.stderr.count("\n") == 1 and res.stderr.startswith("orchardgen: error: "), res.stderr
    for f in fragments:
        assert f in res.stderr, res.stderr
