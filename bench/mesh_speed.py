"""Mesh builder speed: a ~3,000-cylinder tree in one vectorised pass (target: under 0.5 s).

    .venv/bin/python bench/mesh_speed.py
"""

import time

import numpy as np

from orchardgen.trees import mesh as meshing
from orchardgen.trees.procedural import generate


def best_of(fn, repeat=5):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times), float(np.median(times))


def main():
    tree = generate("ufo", 7, 1)
    for segments in (16, 32):
        best, med = best_of(lambda: meshing.tree_meshes(tree, segments))
        faces = sum(m.n_faces for m in meshing.tree_meshes(tree, segments).values())
        print(f"mesh  {len(tree)} cylinders  {segments:2d} segments  {faces:8d} faces  "
              f"best {best * 1000:6.1f} ms  median {med * 1000:6.1f} ms  (target < 500 ms)")


if __name__ == "__main__":
    main()
