"""``orchardgen trees``: validate, inspect, import, generate and mesh tree models."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import click

from orchardgen.commands.types import FiniteFloat
from orchardgen.errors import InputError
from orchardgen.vocab import EXIT_INPUT

log = logging.getLogger("orchardgen.trees")


@click.group("trees")
def group() -> None:
    """Tree models: generate, import, inspect, mesh, validate.

    Cylinder models of dormant trees (orchardgen.tree/1 JSON)."""


@group.command("validate")
@click.argument("files", nargs=-1, required=True)
def validate(files) -> None:
    """Check tree files; one line per file. Exit 2 if any is invalid."""
    from orchardgen.trees import model

    bad = 0
    for f in files:
        try:
            tree = model.load(f)
        except InputError as exc:
            click.echo(f"orchardgen: error: {exc}", err=True)
            bad += 1
            continue
        click.echo(f"ok {f} ({len(tree)} cylinders)")
    if bad:
        raise SystemExit(EXIT_INPUT)


@group.command("info")
@click.argument("file")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def info(file, as_json) -> None:
    """Counts by kind, height, bounding box and total length of one tree."""
    from orchardgen.trees import model

    s = model.load(file).info()
    if as_json:
        click.echo(json.dumps(s, indent=2))
        return
    c = s["counts"]
    lk = s["length_by_kind_m"]
    click.echo(f"tree        {s['tree_id']} ({s['architecture']})")
    click.echo(f"cylinders   {s['cylinders']}: trunk {c['trunk']}, branch {c['branch']}, spur {c['spur']}")
    click.echo(f"height      {s['height_m']:.3f} m")
    lo, hi = s["bbox_min_m"], s["bbox_max_m"]
    click.echo("bbox        x [{:.3f}, {:.3f}]  y [{:.3f}, {:.3f}]  z [{:.3f}, {:.3f}] m".format(
        lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]))
    click.echo(f"length      {s['total_length_m']:.3f} m: trunk {lk['trunk']:.3f}, branch {lk['branch']:.3f},"
               f" spur {lk['spur']:.3f}")


def _write_all(trees, out: str, inputs=()) -> None:
    """Write trees to OUT/<tree_id>.json once all of them have been built (nothing half-written).

    Refuses before writing anything when an output would replace one of the ``inputs``."""
    import os

    from orchardgen import ids
    from orchardgen.trees import model

    tids = [t.tree_id for t in trees]
    dup = {i for i in tids if tids.count(i) > 1}
    if dup:
        raise InputError(f"--out: two inputs give the same tree_id {sorted(dup)[0]!r}")
    out_dir = Path(out)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--out: {out} exists and is not a directory")
    targets = [ids.join(out_dir, "tree", t.tree_id, ".json", where="--out: tree_id") for t in trees]
    for src in inputs:
        for target in targets:
            if target.exists() and os.path.samefile(src, target):
                raise InputError(f"--out: {target} would replace its own input {src}; choose another --out")
    for t, target in zip(trees, targets):
        model.save(t, target)
        click.echo(f"wrote {target} ({len(t)} cylinders)")


@group.command("import-lpy")
@click.argument("files", nargs=-1, required=True)
@click.option("--out", required=True, help="Output directory for <tree_id>.json files.")
def import_lpy(files, out) -> None:
    """Import the lab's L-Py tree metadata (<tree>_metadata.json)."""
    from orchardgen.trees.lpy import import_lpy as run

    results = [run(f) for f in files]
    for r in results:
        for w in r.warnings:
            log.warning(w)
        log.info(f"{r.tree.tree_id}: {r.repaired_axes} axes taken from the centroid chain; root collar {r.collar}")
    _write_all([r.tree for r in results], out, files)


@group.command("import-qsm")
@click.argument("files", nargs=-1, required=True)
@click.option("--out", required=True, help="Output directory for <tree_id>.json files.")
@click.option("--spur-max-length", type=FiniteFloat(lo=0, lo_open=True, hi=10), default=0.20, show_default=True,
              help="A terminal branch no longer than this (m) ...")
@click.option("--spur-max-radius", type=FiniteFloat(lo=0, lo_open=True, hi=1), default=0.008, show_default=True,
              help="... and no thicker than this (m) is a spur.")
def import_qsm(files, out, spur_max_length, spur_max_radius) -> None:
    """Import TreeQSM cylinder tables (17 numeric columns)."""
    from orchardgen.trees.qsm import import_qsm as run

    _write_all([run(f, spur_max_length, spur_max_radius) for f in files], out, files)


@group.command("generate")
@click.option("--arch", required=True, type=click.Choice(["envy", "ufo", "tiny"]))
@click.option("--count", type=click.IntRange(1, 100000), default=1, show_default=True)
@click.option("--seed", type=click.IntRange(0, 2 ** 63 - 1), default=0, show_default=True)
@click.option("--start-index", type=click.IntRange(0, 10 ** 7), default=0, show_default=True,
              help="Index of the first tree (tree i depends only on arch, seed and index).")
@click.option("--out", required=True, help="Output directory; receives one <tree_id>.json per tree.")
def generate(arch, count, seed, start_index, out) -> None:
    """Seeded procedural trees: same arguments, byte-identical files."""
    from orchardgen.trees.procedural import generate as run

    _write_all([run(arch, seed, start_index + i) for i in range(count)], out)


@group.command("mesh")
@click.argument("file")
@click.option("--out", required=True, help="Output .ply or .glb file.")
@click.option("--segments", type=click.IntRange(3, 256), default=16, show_default=True,
              help="Vertices per ring (3..256).")
def mesh(file, out, segments) -> None:
    """Tapered capped frusta, one mesh per kind, as PLY or GLB."""
    from orchardgen.trees import mesh as meshing
    from orchardgen.trees import model

    tree = model.load(file)
    meshing.export(tree, out, segments)
    click.echo(f"wrote {out} ({len(tree)} cylinders, {segments} segments)")
