"""The README's *Using the data* examples (pandas, Hugging Face datasets, the reader, PyTorch, WebDataset), run as
printed: every ```sh command and ```python block of that section, in order, in a folder where `data/default` is the
shared tiny dataset."""

import os
import re
import shlex

import pytest

from tests.helpers import ROOT

pytestmark = pytest.mark.blender  # the shared tiny dataset


def section_blocks(title: str = "## Using the data") -> list[tuple[str, str]]:
    text = (ROOT / "README.md").read_text()
    start = text.index(f"\n{title}\n")
    end = text.find("\n## ", start + 1)
    body = text[start:end if end > 0 else None]
    return re.findall(r"```(sh|python)\n(.*?)```", body, flags=re.S)


def test_the_section_has_the_promised_examples():
    blocks = section_blocks()
    code = "\n".join(c for k, c in blocks if k == "python")
    for needle in ("pd.read_parquet", "datasets.load_dataset", "orchardgen.dataset.open", "DataLoader", "wds.WebDataset"):
        assert needle in code, needle
    for kind, c in blocks:
        if kind == "python":
            assert len(c.strip().splitlines()) <= 5, c  # five lines each


def test_readme_examples_run_as_printed(ref, tmp_path, cli, monkeypatch):
    import datasets

    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "default").symlink_to(ref)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(datasets.config, "HF_DATASETS_CACHE", str(tmp_path / "hf-cache"))
    ran = 0
    for kind, code in section_blocks():
        if kind == "sh":
            for line in code.splitlines():
                if line.startswith("orchardgen "):
                    res = cli(*shlex.split(line)[1:])
                    assert res.exit_code == 0, (line, res.output)
                    ran += 1
        else:
            namespace = {"__name__": "readme_example"}
            exec(compile(code, f"README.md example {ran}", "exec"), namespace)
            ran += 1
            if "f" in namespace and hasattr(namespace["f"], "keys"):
                assert "depth" in namespace["f"]
    assert ran == 7 and os.path.isdir("data/default-hf") and os.path.isdir("data/default-wds")
