"""``dataset preview``: a gallery page of a few frames per shard (:func:`write_gallery`); and the sensor previews of
``predictions sensor`` (:func:`write_sensor_gallery`).

The gallery (``OUT/index.html``) shows each frame as four panels — RGB | depth | labels over the RGB | tree parts with
their cut points — under column headings, grouped by shard (split / tree / material / camera set) with a contents
list, and filters by split, tree and camera set (also as the page's address: ``index.html#split=val&tree=T``).
Depth has **one colour scale for the whole page** (log turbo, near = red, from the 0.5th to the 99.5th percentile
of the depths shown), drawn with its ticks in metres as the legend beside the class colours. The page checks its
images once loaded and says in its footer (and in ``body`` attributes ``data-images``, ``data-images-loaded``,
``data-shown``) how many loaded and how many frames the filters show. Panels wider than :data:`PANEL_WIDTH` are
scaled down (RGB by area; depth, labels and parts by nearest neighbour).
"""

from __future__ import annotations

import html
from pathlib import Path

import cv2
import numpy as np

from orchardgen import vocab
from orchardgen import atomic, ids
from orchardgen import frames as frames_mod
from orchardgen.preview import (HOLE_COLOUR, LABEL_COLOURS, depth_colour, depth_ramp, depth_ticks, instances_panel,
                                labels_overlay, write_sensor_sheet)

SHEET_COLUMNS = ("frame_id", "shot", "view", "box_present", "rgb", "depth", "labels", "part_ids", "parts")
PANEL_WIDTH = 480
PANELS = (("rgb", "RGB"), ("depth", "depth (m)"), ("labels", "labels"), ("parts", "tree parts and cut points"))
#: Depth values pooled per frame for the page's colour scale.
SCALE_SAMPLES = 20000


def _shown(ds, per_shard: int):
    """(entry, the first ``per_shard`` frames of its shard) for every shard, decoded on demand."""
    for entry in ds.shards:
        frames = []
        for i, f in enumerate(ds.rows(entry, columns=SHEET_COLUMNS)):
            if i >= per_shard:
                break
            frames.append(f)
        yield entry, frames


def page_scale(ds, per_shard: int) -> tuple[float, float]:
    """The depth colour scale of the page: 0.5th and 99.5th percentiles of a sample of every shown frame's depths."""
    pooled = []
    for entry in ds.shards:
        for i, f in enumerate(ds.rows(entry, columns=["frame_id", "depth"])):
            if i >= per_shard:
                break
            d = f["depth"][f["depth"] > 0]
            pooled.append(d[:: max(1, d.size // SCALE_SAMPLES)])
    d = np.concatenate(pooled) if pooled else np.zeros(0, np.float32)
    if d.size == 0:
        return 0.1, 1.0
    lo, hi = (float(x) for x in np.percentile(d, [0.5, 99.5]))
    return lo, max(hi, lo * 1.001 + 1e-3)


def _small(img: np.ndarray, nearest: bool) -> np.ndarray:
    H, W = img.shape[:2]
    if W <= PANEL_WIDTH:
        return img
    h = max(1, round(H * PANEL_WIDTH / W))
    return cv2.resize(img, (PANEL_WIDTH, h), interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)


def _panels(f, lo: float, hi: float) -> dict[str, np.ndarray]:
    dcol, _, _ = depth_colour(f["depth"], lo, hi)
    out = {"rgb": _small(f["rgb"], False), "depth": _small(dcol, True),
           "labels": _small(labels_overlay(f["rgb"], f["labels"]), True)}
    if f.get("part_ids") is not None:
        out["parts"] = _small(instances_panel(f["rgb"], f["part_ids"], f.get("parts")), True)
    return out


def write_gallery(data_dir, out_dir, per_shard: int = 2) -> int:
    """The gallery of the first ``per_shard`` frames of every shard in ``out_dir``; returns the number of frames."""
    from orchardgen import dataset

    ds = dataset.open(data_dir)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lo, hi = page_scale(ds, per_shard)
    atomic.write_bytes(out / "depth_scale.png", frames_mod.encode_png(depth_ramp(lo, hi)))
    sections, toc = [], {}
    n = 0
    for entry, shown in _shown(ds, per_shard):
        sid = ids.join(out, "task", entry["task_id"], where=f"{entry['path']}: task_id").name
        rows = []
        for f in shown:
            cells = []
            for key, img in _panels(f, lo, hi).items():
                p = ids.join(out, "frame", f["frame_id"], f".{key}.png", where=f"{entry['path']}: frame_id")
                atomic.write_bytes(p, frames_mod.encode_png(img))
                cells.append(f'<img src="{html.escape(p.name)}" alt="{key}" title="{key}">')
            d = f["depth"][f["depth"] > 0]
            rng = f"{d.min():.2f}–{d.max():.2f} m" if d.size else "no surface"
            rows.append(f'<figure class="row">{"".join(cells)}<figcaption>{html.escape(f["frame_id"])} · shot'
                        f' {f["shot"]} · view {html.escape(str(f["view"]))} · depth {rng}'
                        f'{" · box" if f["box_present"] else ""}</figcaption></figure>')
            n += 1
        heads = "".join(f"<span>{html.escape(t)}</span>" for k, t in PANELS
                        if k != "parts" or any(f.get("part_ids") is not None for f in shown))
        attrs = " ".join(f'data-{k}="{html.escape(entry[v])}"' for k, v in
                         (("split", "split"), ("tree", "tree_id"), ("set", "camera_set")))
        title = " / ".join(html.escape(entry[k]) for k in ("split", "tree_id", "material", "camera_set"))
        sections.append(f'<section class="shard" id="{html.escape(sid)}" {attrs} data-frames="{len(shown)}">\n'
                        f'<h2>{title} <small>({len(shown)} of {entry["rows"]} frames)</small></h2>\n'
                        f'<div class="row head">{heads}</div>\n' + "\n".join(rows) + "\n</section>")
        toc.setdefault(entry["split"], {}).setdefault(entry["tree_id"], []).append(
            (sid, f'{entry["material"]} / {entry["camera_set"]}'))
    atomic.write_text(out / "index.html", _page(ds, sections, toc, lo, hi, n))
    return n


def _options(name: str, values) -> str:
    opts = "".join(f'<option value="{html.escape(v)}">{html.escape(v)}</option>' for v in sorted(values))
    return f'<option value="">all</option>{opts}'


def _page(ds, sections, toc, lo, hi, n) -> str:
    man = ds.manifest
    t = man["totals"]
    ticks = "".join(f'<span style="left:{100 * pos:.2f}%">{v:g}</span>' for v, pos in depth_ticks(lo, hi))
    swatches = "".join(
        f'<li><i style="background:#{"".join(f"{int(c):02x}" for c in LABEL_COLOURS[i])}"></i>{html.escape(name)}</li>'
        for name, i in vocab.LABELS.items() if i > 0)
    contents = "".join(
        f"<li><b>{html.escape(split)}</b><ul>" + "".join(
            f"<li>{html.escape(tree)}: " + ", ".join(f'<a href="#{html.escape(sid)}">{html.escape(label)}</a>'
                                                     for sid, label in items) + "</li>"
            for tree, items in trees.items()) + "</ul></li>"
        for split, trees in toc.items())
    splits = {e["split"] for e in ds.shards}
    trees = {e["tree_id"] for e in ds.shards}
    sets = {e["camera_set"] for e in ds.shards}
    name = html.escape(str(man.get("name")))
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{name} preview</title>
<style>
body{{font-family:system-ui,sans-serif;margin:0;background:#f6f6f6;color:#222;font-size:15px}}
header,main,footer{{padding:0 1.2em}} h1{{font-size:1.5em;margin:.6em 0 .2em}} h2{{font-size:1.1em;margin:1.2em 0 .4em}}
h2 small{{font-weight:normal;color:#555}}
nav{{position:sticky;top:0;z-index:2;background:#fff;border-bottom:1px solid #ccc;padding:.5em 1.2em;display:flex;
  gap:1.2em;align-items:center;flex-wrap:wrap}}
nav label{{font-weight:600}} nav select{{font-size:1em;margin-left:.3em}}
.legend{{display:flex;gap:2.5em;flex-wrap:wrap;align-items:flex-start;margin:.6em 0}}
.scale{{position:relative;width:512px;padding-bottom:1.4em}} .scale img{{display:block;width:512px;height:18px}}
.scale span{{position:absolute;top:20px;transform:translateX(-50%);font-size:.9em}}
.classes{{list-style:none;margin:0;padding:0;display:flex;flex-wrap:wrap;gap:.4em 1em;max-width:34em}}
.classes i{{display:inline-block;width:1em;height:1em;border:1px solid #666;vertical-align:-.15em;margin-right:.3em}}
.row{{display:grid;grid-template-columns:repeat(4,minmax(0,1fr));gap:4px;margin:0 0 .2em 0}}
.row img{{width:100%;image-rendering:pixelated;display:block}} .head span{{font-weight:600;font-size:.95em}}
figure{{margin:0 0 .8em 0}} figcaption{{grid-column:1/-1;font-size:.9em;color:#333}}
details{{margin:.5em 0}} details ul{{margin:.2em 0}} footer{{padding:1em 1.2em;color:#444}}
.hidden{{display:none}}
</style></head><body>
<header>
<h1>{name}: {t['frames']} frames, {t['shards']} shards, {t['trees']} trees</h1>
<p>{n} frames shown ({", ".join(f"{html.escape(s)} {sum(1 for e in ds.shards if e['split'] == s)} shards" for s in sorted(splits))}).
Panels: RGB | planar depth on the page's one colour scale | labels over the RGB | tree parts in random colours with
cut points (white rings: visible; grey crosses: hidden).</p>
<div class="legend">
<div><b>depth, metres</b> (log scale, black: no surface)<div class="scale"><img src="depth_scale.png" alt="depth colour scale {lo:.2f} to {hi:.2f} m">{ticks}</div></div>
<div><b>labels</b><ul class="classes">{swatches}</ul></div>
</div>
</header>
<nav id="filters">
<span><label for="f-split">split</label><select id="f-split" data-key="split">{_options("split", splits)}</select></span>
<span><label for="f-tree">tree</label><select id="f-tree" data-key="tree">{_options("tree", trees)}</select></span>
<span><label for="f-set">camera set</label><select id="f-set" data-key="set">{_options("set", sets)}</select></span>
<span id="count"></span>
</nav>
<main>
<details><summary>contents</summary><ul>{contents}</ul></details>
{chr(10).join(sections)}
</main>
<footer id="status">checking images…</footer>
<script>
const sel = Array.from(document.querySelectorAll("nav select"));
function apply() {{
  const want = Object.fromEntries(sel.map(s => [s.dataset.key, s.value]));
  let shown = 0, total = 0;
  for (const sec of document.querySelectorAll("section.shard")) {{
    const ok = Object.entries(want).every(([k, v]) => !v || sec.dataset[k] === v);
    sec.classList.toggle("hidden", !ok);
    total += +sec.dataset.frames;
    if (ok) shown += +sec.dataset.frames;
  }}
  document.body.dataset.shown = shown;
  document.getElementById("count").textContent = `showing ${{shown}} of ${{total}} frames`;
  const h = sel.filter(s => s.value).map(s => `${{s.dataset.key}}=${{encodeURIComponent(s.value)}}`).join("&");
  history.replaceState(null, "", h ? "#" + h : location.pathname);
}}
const fromHash = new URLSearchParams(location.hash.slice(1));
for (const s of sel) {{
  if (fromHash.has(s.dataset.key)) s.value = fromHash.get(s.dataset.key);
  s.addEventListener("change", apply);
}}
apply();
window.addEventListener("load", () => {{
  const imgs = Array.from(document.images);
  const bad = imgs.filter(i => !(i.complete && i.naturalWidth > 0));
  document.body.dataset.images = imgs.length;
  document.body.dataset.imagesLoaded = imgs.length - bad.length;
  document.getElementById("status").textContent = bad.length
    ? `${{bad.length}} of ${{imgs.length}} images did not load: ${{bad.slice(0, 5).map(i => i.getAttribute("src")).join(", ")}}`
    : `all ${{imgs.length}} images loaded`;
}});
</script>
</body></html>
"""


def write_sensor_gallery(out_dir, title: str, items) -> int:
    """Sensor sheets (:func:`orchardgen.preview.sensor_sheet`) of ``items`` — dicts with ``frame_id``, ``rgb``,
    ``depth`` (the perfect planar depth) and ``sensor`` (the sensor's depth, NaN = no measurement) — as
    ``<frame_id>.png`` in ``out_dir`` with an index.html, every file written atomically; returns the count."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures = []
    for it in items:
        sheet = ids.join(out, "frame", it["frame_id"], ".png", where="frame_id")
        info = write_sensor_sheet(sheet, it["rgb"], it["depth"], it["sensor"])
        med = info["median_abs_error"]
        figures.append(
            f'<figure><img src="{html.escape(sheet.name)}" loading="lazy"><figcaption>{html.escape(it["frame_id"])}'
            f" · depth scale {info['lo']:.2f}–{info['hi']:.2f} m · {100 * info['coverage']:.1f} % of the surface"
            f" measured, {info['holes']} hole pixels"
            + (f" · median |error| {1000 * med:.1f} mm" if med is not None else "")
            + f" · error scale ±{1000 * info['limit']:g} mm</figcaption></figure>")
    hole = "#{:02x}{:02x}{:02x}".format(*HOLE_COLOUR)
    page = f"""<!doctype html>
<html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>body{{font-family:sans-serif;margin:1em;background:#fafafa}} img{{max-width:100%}}
figure{{margin:0 0 1em 0}} figcaption{{font-size:0.85em;color:#333}}</style></head><body>
<h1>{html.escape(title)}</h1>
<p>Each sheet: RGB | perfect planar depth | sensor depth (the same log colour scale, metres, bar beside it;
holes — no measurement on a surface — in <span style="color:{hole}">magenta</span>; black: no surface and no
measurement) | signed error sensor − perfect (blue: too near, red: too far, white: exact, saturated at the
scale in its corner; holes magenta).</p>
{chr(10).join(figures)}
</body></html>
"""
    atomic.write_text(out / "index.html", page)
    return len(figures)
