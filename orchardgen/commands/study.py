"""``orchardgen study run``: the paper's study from one recipe (orchardgen/study/)."""

from __future__ import annotations

from pathlib import Path

import click

from orchardgen.cluster.options import resource_options
from orchardgen.commands import group as command_group


def _seeds(text):
    """--seeds: None when not given; else distinct whole numbers >= 0, at least one."""
    if text is None:
        return None
    try:
        seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise click.BadParameter(f"a comma-separated list of seeds, got {text!r}", param_hint="--seeds") from None
    if not seeds:
        raise click.BadParameter(f"must list at least one seed, got {text!r}", param_hint="--seeds")
    if any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise click.BadParameter(f"seeds must be distinct whole numbers >= 0, got {text!r}", param_hint="--seeds")
    return seeds


@command_group("study")
def group() -> None:
    """The paper's study from one recipe, resumable.

    Every step from predictions to tables; verified steps are skipped on a rerun."""


@group.command("run")
@click.argument("recipe")
@click.option("--out", required=True, help="Study directory: data/, calib/, finetune/, refine/, tables/, report.html.")
@click.option("--dry-run", is_flag=True, help="List the steps (verified ones marked) and a cost estimate; run nothing.")
@click.option("--executor", type=click.Choice(["local", "slurm"]), default="local", show_default=True,
              help="local: one step after another in this process; slurm: one submitit job per step, with "
                   "afterok dependencies.")
@click.option("--weights", default=None, help="DA2 weights replacing 'tiny' (models and finetune.init).")
@click.option("--seeds", default=None, help="Replace the recipe's seeds, e.g. 0,1.")
@click.option("--fresh-processes", is_flag=True, help="Run every step in a fresh process (default: in this one; "
              "rendering always runs in a fresh one).")
@resource_options
@click.option("--wait", is_flag=True, help="slurm: wait for the jobs, then report the study's steps.")
def run_cmd(recipe, out, dry_run, executor, weights, seeds, fresh_processes, wait, **kw):
    """Run a study recipe (studies/small.toml, studies/paper.toml): predictions → calibration sweep → box
    anchors → fine-tuning per box-loss mode and composition → predict → refiner grid → tables and report.html.
    Verified steps are skipped, so a killed study reruns where it stopped."""
    from orchardgen.cluster.options import pop_resources
    from orchardgen.study import recipe as recipes
    from orchardgen.study import runner
    from orchardgen.study.steps import plan

    res, signal_before = pop_resources(kw)  # "slurm: ..." options, checked before anything is written
    from orchardgen.study.checks import check_inputs

    rec = recipes.load(recipe, weights=weights, seeds=_seeds(seeds))
    check_inputs(rec, out, recipe, planned=dry_run)  # every path, predictor and camera set, before any write
    steps = plan(rec, out)
    if dry_run:
        from orchardgen.study import counts

        click.echo(counts.text(counts.rows(rec, steps, out)))
        total = 0.0
        for s in steps:
            ok = runner.verified(out, s)
            total += 0 if ok else s.cost_s
            click.echo(f"{'done' if ok else 'todo'}  {s.id:<48} ~{s.cost_s:8.0f} s  {s.describe()}")
        todo = sum(not runner.verified(out, s) for s in steps)
        click.echo(f"{len(steps)} steps, {todo} to run, ≈{total / 60:.1f} min estimated on this machine's CPU "
                   "(rough: per-frame constants; a GPU is much faster for predict/train/refine)")
        return
    if executor == "slurm":
        from orchardgen.cluster import scheduler

        scheduler.check(res)
        jobs = runner.submit(out, steps, Path(recipe).resolve(), weights=weights,
                             seeds=rec.seeds, res=res, signal_before=signal_before)
        for sid, jid in jobs:
            click.echo(f"{jid}  {sid}")
        click.echo(f"submitted {len(jobs)} jobs (afterok chain); rerun `orchardgen study run {recipe} --out {out}"
                   " --executor slurm` to resubmit what is not verified")
        if wait:
            scheduler.wait_for(out, [jid for _, jid in jobs])
            todo = [s.id for s in steps if s.kind != "tables" and not runner.verified(out, s)]
            click.echo(f"{len(steps) - len(todo)} of {len(steps)} steps verified"
                       + (f"; not verified: {', '.join(todo[:5])}" if todo else ""))
            if todo:
                raise SystemExit(1)
        return
    res = runner.run_local(out, steps, rec, fresh=fresh_processes)
    click.echo(f"study {rec.name}: {res['ran']} steps run, {res['verified']} verified and skipped; "
               f"tables written to {Path(out) / 'tables'}, report {Path(out) / 'report.html'}")
