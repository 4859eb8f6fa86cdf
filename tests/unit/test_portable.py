"""Portable datasets: no machine path is written under DATA; a dataset copied elsewhere (and its recipe
copied anywhere) validates, reads and resumes without re-rendering.

Here: the tests of it that start no process and render nothing; the rest is in tests/e2e/test_portable.py.
"""

import os
from pathlib import Path


from orchardgen.dataset import plan as plans
from orchardgen.dataset import recipe as drecipes
from tests.helpers import DATA
from tests.helpers.recipes import _copy_recipe


def test_plan_identity_does_not_depend_on_where_the_recipe_sits(tmp_path):
    docs = []
    for where, spelled in (("x", None), ("y/z", "rel")):
        rp = _copy_recipe(tmp_path / where)
        if spelled == "rel":  # the same recipe named by a relative path
            rp = Path(os.path.relpath(rp))
        docs.append(plans.make_plan(drecipes.load(rp), tmp_path / f"data_{len(docs)}"))
    original = plans.make_plan(drecipes.load(DATA / "tiny_dataset.toml"), tmp_path / "data_orig")
    for doc in docs:
        assert doc["sha256"] == original["sha256"]
        assert [t["config_hash"] for t in doc["tasks"]] == [t["config_hash"] for t in original["tasks"]]
        assert doc["scene"]["path"] == "small_scene.toml"
        assert doc["recipe"]["file"] == "tiny_dataset.toml"
        assert doc["scene"]["sha256"] == original["scene"]["sha256"]


