"""The study runner: one recipe (``orchardgen.study/1``) strings predictions, calibration, box anchors,
fine-tuning, refinement and the tables together (``orchardgen study run RECIPE --out DIR``).

No torch here: steps run orchardgen's own commands (in this process or a fresh one); only those import torch.
"""
