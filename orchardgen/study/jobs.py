"""The study's typed calls of the stages whose library function takes plain arguments: ``dataset build``
(:func:`orchardgen.dataset.build.build`) and ``predictions import`` (:func:`orchardgen.depth.predictions.import_dir`),
the functions their commands call."""

from __future__ import annotations

from dataclasses import dataclass

from orchardgen.errors import InputError


@dataclass(frozen=True)
class BuildJob:
    """``orchardgen dataset build RECIPE --out OUT --jobs JOBS``: every task rendered and the dataset finalized."""

    recipe: str
    out: str
    jobs: int = 1

    def run(self) -> dict:
        from orchardgen.dataset.build import build

        r = build(self.recipe, self.out, jobs_n=self.jobs)
        if r["failed"] or r["failed_before"] or r["problems"] or not r["all_done"]:
            first = next(iter(r["errors"].values()), None) or (r["problems"] or ["not every task is done"])[0]
            raise InputError(f"{self.out}: dataset build did not finish: {r['failed']} failed,"
                             f" {len(r['problems'])} problem(s) ({str(first).splitlines()[0]})")
        return r


@dataclass(frozen=True)
class ImportJob:
    """``orchardgen predictions import DATA --name NAME --from FROM --pattern P --kind K [--scale S]``."""

    data: str
    name: str
    from_dir: str
    pattern: str = "{frame_id}.npy"
    kind: str = "metric"
    scale: float | None = None

    def run(self) -> dict:
        from orchardgen.depth.predictions import import_dir

        return import_dir(self.data, self.name, self.from_dir, self.pattern, self.kind, self.scale)
