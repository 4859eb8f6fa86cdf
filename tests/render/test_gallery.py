"""The preview gallery in a real headless Chromium (Debian's `chromium`; .ci/run installs it): every image loads,
the filters narrow the page (also from its address), one depth colour scale for the page; a screenshot is saved."""

import os
import re
import shutil
import subprocess

import numpy as np
import pytest

from orchardgen import dataset
from orchardgen import frames as frames_mod

pytestmark = pytest.mark.blender  # the shared tiny dataset
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
#: Where the screenshot of the last run is kept (to look at).
SHOT = "gallery.png"


def _chromium(*args, timeout=120):
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--no-first-run",
           "--disable-extensions", "--disable-dev-shm-usage", *map(str, args)]
    env = {**os.environ, "DBUS_SESSION_BUS_ADDRESS": "disabled:"}  # no session bus here: do not wait for one
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)


def _body(url):
    res = _chromium("--virtual-time-budget=3000", "--dump-dom", url)
    assert res.returncode == 0, res.stderr[-2000:]
    m = re.search(r"<body([^>]*)>", res.stdout)
    assert m, res.stdout[:500]
    return dict(re.findall(r'data-([\w-]+)="([^"]*)"', m.group(1))), res.stdout


@pytest.fixture(scope="module")
def gallery(ref, tmp_path_factory):
    from orchardgen.dataset.gallery import write_gallery

    out = tmp_path_factory.mktemp("gallery")
    assert write_gallery(ref, out, per_shard=2) == 12
    return out


def test_one_depth_scale_for_the_page(ref, gallery):
    from orchardgen.dataset.gallery import page_scale
    from orchardgen.preview import depth_colour

    lo, hi = page_scale(dataset.open(ref), 2)
    for f in list(dataset.open(ref))[:4]:
        want, _, _ = depth_colour(f["depth"], lo, hi)
        got = frames_mod.decode_png((gallery / f"{f['frame_id']}.depth.png").read_bytes(), rgb=True)
        assert np.array_equal(got, want)  # every frame on the page's scale, not its own
    page = (gallery / "index.html").read_text()
    assert f"depth colour scale {lo:.2f} to {hi:.2f} m" in page and 'id="f-tree"' in page and 'id="f-set"' in page


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium on PATH (.ci/run installs Debian's chromium)")
def test_gallery_in_headless_chromium(gallery):
    url = (gallery / "index.html").as_uri()
    body, dom = _body(url)
    assert body["images"] == body["images-loaded"] == str(12 * 4 + 1), body  # panels and the depth scale
    assert body["shown"] == "12" and "all 49 images loaded" in dom
    body, dom = _body(url + "#split=train&tree=tiny_s5_001&set=front")  # the filters, from the page's address
    assert body["shown"] == "2" and "showing 2 of 12 frames" in dom
    visible = re.findall(r'<section class="shard" id="([^"]+)"', dom)
    hidden = re.findall(r'<section class="shard hidden" id="([^"]+)"', dom)
    assert visible == ["tiny_s5_001.bark_brown.front"] and len(hidden) == 5
    res = _chromium("--window-size=1400,1100", f"--screenshot={gallery / SHOT}", url)
    assert res.returncode == 0 and (gallery / SHOT).stat().st_size > 10000, res.stderr[-2000:]
    shot = frames_mod.decode_png((gallery / SHOT).read_bytes(), rgb=True)
    assert shot.shape[:2] == (1100, 1400) and shot.std() > 20  # a page with pictures, not a blank one
    keep = gallery.parent.parent / SHOT  # outside the per-test folders, for a person to look at
    shutil.copy(gallery / SHOT, keep)
    print(f"screenshot: {keep}")


def test_a_missing_image_is_reported_by_the_page(gallery, tmp_path):
    if CHROMIUM is None:
        pytest.skip("no chromium on PATH")
    page = tmp_path / "g"
    shutil.copytree(gallery, page)
    victim = next(page.glob("*.labels.png"))
    victim.unlink()
    body, dom = _body((page / "index.html").as_uri())
    assert body["images-loaded"] == str(int(body["images"]) - 1)
    assert "1 of 49 images did not load" in dom and victim.name in dom
