"""``orchardgen refine sweep``: the ablation grid (model × inputs × pairs × fusion) over seeds, each run
trained, used to predict the validation split and scored with ``eval`` — a table like the paper's Table 15
(validation RMSE, mean ± std over seeds)."""

from __future__ import annotations

import csv
import io
import itertools
import json
from pathlib import Path

import numpy as np

from orchardgen import atomic
from orchardgen.refine.train import RefineConfig, predict, train


def sweep(data_dir, pred: str, out_dir, models=("cnn",), inputs=("rgbd",), pairs=(1,), fusions=(True,), seeds=(0,),
          epochs: int = 5, size=(224, 168), target: str = "tree", mask: str = "tree") -> list[dict]:
    from orchardgen.calib.evaluate import evaluate

    out = Path(out_dir)
    rows = []
    for model, inp, n, fusion in itertools.product(models, inputs, pairs, fusions):
        tag = f"{model}_{inp}_p{n}_{'fusion' if fusion else 'nofusion'}"
        rmses = []
        for seed in seeds:
            run = out / "runs" / f"{tag}_s{seed}"
            cfg = RefineConfig(pred=pred, model=model, inputs=inp, pairs=n, fusion=fusion, width=size[0],
                               height=size[1], target=target, epochs=epochs, seed=seed)
            train(data_dir, cfg, run)
            name = f"{pred}.refine.{tag}.s{seed}"
            predict(run, data_dir, name, cfg.val_split)
            doc, _ = evaluate(data_dir, name, mask, split=cfg.val_split)
            rmses.append(doc["pooled"]["rmse"])
        rows.append({"model": model, "inputs": inp, "pairs": n, "fusion": fusion, "seeds": len(seeds),
                     "val_rmse_mean": float(np.mean(rmses)), "val_rmse_std": float(np.std(rmses)),
                     "val_rmse": rmses})
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=["model", "inputs", "pairs", "fusion", "seeds", "val_rmse_mean", "val_rmse_std"],
                       lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    w.writerows(rows)
    atomic.write_text(out / "sweep.csv", buf.getvalue())
    atomic.write_text(out / "sweep.json", json.dumps(rows, indent=1))
    lines = [f"| model | inputs | pairs | fusion | val RMSE {mask} (m), mean ± std over {len(seeds)} seeds |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['model']} | {r['inputs']} | {r['pairs']} | {'on' if r['fusion'] else 'off'} |"
                     f" {r['val_rmse_mean']:.4f} ± {r['val_rmse_std']:.4f} |")
    atomic.write_text(out / "table.md", "\n".join(lines) + "\n")
    return rows
