"""``orchardgen scene``: ``render`` one tree through a scene recipe → frames (RGB, depth, labels, JSON);
``devices``: what Cycles can render on."""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path

import click

from orchardgen.commands import group as command_group
from orchardgen.commands.types import render_device_option
from orchardgen.errors import InputError

log = logging.getLogger("orchardgen.render")


def parse_resolution(value: str | None):
    if value is None:
        return None
    try:
        w, h = (int(x) for x in value.lower().split("x"))
    except ValueError:
        raise InputError(f"--resolution: must be WIDTHxHEIGHT like 640x360, got {value!r}") from None
    if not (8 <= w <= 16384 and 8 <= h <= 16384):
        raise InputError(f"--resolution: width and height must be 8..16384, got {value!r}")
    return (w, h)


@command_group("scene")
def group() -> None:
    """Render one tree with a scene recipe; list devices.

    Blender (Cycles) in a fresh worker process; --render-device picks the Cycles device."""


@group.command("render")
@click.option("--recipe", required=True, help="Scene recipe (blender_scenes/*.toml).")
@click.option("--tree", "tree_path", required=True, help="Tree model (orchardgen.tree/1 JSON).")
@click.option("--out", required=True, help="Output directory for the frames.")
@click.option("--camera-set", "camera_sets", multiple=True, help="Camera set to render (repeatable; default all).")
@click.option("--resolution", help="Override the recipe's resolution, WIDTHxHEIGHT.")
@click.option("--samples", type=click.IntRange(1, 65536), help="Cycles samples (default: the recipe's).")
@click.option("--seed", type=click.IntRange(min=0, max=2**31 - 1), help="Scene seed (default: the recipe's).")
@click.option("--material", help="Bark material (default: the recipe's).")
@click.option("--texture-dir", type=click.Path(), help="Your own bark images (colour + normal map) instead.")
@click.option("--denoise", type=click.Choice(["none", "oidn"]), help="Denoiser (default: the recipe's).")
@render_device_option("Cycles device (default: the recipe's; auto = OptiX, then CUDA, then HIP, then CPU).")
@click.option("--gt-only", is_flag=True, help="Depth and labels only: 1 sample, no denoising, no bounces.")
@click.option("--preview", is_flag=True, help="Also write a contact sheet per frame (<frame_id>.preview.png).")
def render(recipe, tree_path, out, camera_sets, resolution, samples, seed, material, texture_dir, denoise,
           render_device, gt_only, preview) -> None:
    """Render a tree with a scene recipe: RGB, planar metric depth, labels, K and pose per camera."""
    from orchardgen.scene import job as jobs
    from orchardgen.scene import recipe as recipes
    from orchardgen.trees import model

    rec = recipes.load(recipe)
    tree = model.load(tree_path)
    res = parse_resolution(resolution)
    sets = recipes.pick_sets(rec, camera_sets)
    if res is not None:
        sets = [replace(s, resolution=res) for s in sets]
    seed = rec.render.seed if seed is None else seed
    out_dir = Path(out)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--out: {out} exists and is not a directory")
    built = [jobs.build(rec, tree, tree_path, cs, out_dir=out_dir, seed=seed,
                        samples=samples or rec.render.samples, gt_only=gt_only, material=material,
                        texture_dir=texture_dir, denoise=denoise, device=render_device) for cs in sets]
    total = sum(len(j.frames) for j in built)
    existed = out_dir.exists()
    try:
        _render_jobs(sets, built, tree, out_dir, total, preview)
    except BaseException:
        if not existed and out_dir.is_dir() and not any(out_dir.iterdir()):
            out_dir.rmdir()  # nothing was rendered: leave nothing behind
        raise
    click.echo(f"rendered {total} frames of {tree.tree_id} to {out_dir}")


def _render_jobs(sets, built, tree, out_dir, total, preview) -> None:
    from orchardgen import frames
    from orchardgen.scene.run import run_job

    done = 0
    for cs, job in zip(sets, built):
        def progress(i, n, fid, secs):
            log.info(f"[{done + i}/{total}] {fid} ({secs:.2f} s)")

        run_job(job, out_dir / f".job-{tree.tree_id}-{cs.name}.json", progress)
        done += len(job.frames)
        if preview:
            from orchardgen.preview import write_contact_sheet

            for fr in job.frames:
                f = frames.read(out_dir, fr.frame_id)
                write_contact_sheet(out_dir / f"{fr.frame_id}.preview.png", f["rgb"], f["depth"], f["labels"],
                                    f.get("part_ids"), f.get("parts"))


@group.command("devices")
def devices_cmd() -> None:
    """The render devices Cycles reports on this machine (in a fresh Blender process)."""
    from orchardgen.scene.run import list_devices

    from orchardgen.render.devices import pick

    found = list_devices()
    auto = pick("auto", found)
    for t, names in found.items():
        click.echo(f"{t:6s} {len(names)}: {', '.join(names)}")
    click.echo(f"--render-device auto would use: {auto.lower()}")
