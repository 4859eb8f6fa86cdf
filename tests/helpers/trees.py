"""Tree documents for the tree-model tests: a valid document, edits of one field, the cases written to disk."""

import json

from orchardgen.trees import model


def _doc(**over):
    doc = {
        "schema": "orchardgen.tree/1", "tree_id": "t1", "architecture": "other", "units": "m",
        "frame": dict(model.FRAME), "source": {"made_by": "hand"},
        "cylinders": [
            {"id": 10, "kind": "trunk", "part": "trunk_1", "parent": None, "start": [0, 0, 0], "end": [0, 0, 0.5],
             "radius_start": 0.02, "radius_end": 0.018},
            {"id": 11, "kind": "trunk", "part": "trunk_1", "parent": 10, "start": [0, 0, 0.5], "end": [0, 0, 1.0],
             "radius_start": 0.018, "radius_end": 0.015},
            {"id": 12, "kind": "branch", "part": "branch_1", "parent": 11, "start": [0, 0, 0.7],
             "end": [0.4, 0, 0.9], "radius_start": 0.01, "radius_end": 0.006},
            {"id": 13, "kind": "spur", "part": "spur_1", "parent": 12, "start": [0.2, 0, 0.8],
             "end": [0.2, 0.05, 0.85], "radius_start": 0.005, "radius_end": 0.003},
        ],
    }
    doc.update(over)
    return doc


def _set(path, value):
    def edit(doc):
        target = doc
        for k in path[:-1]:
            target = target[k]
        target[path[-1]] = value
        return doc
    return edit


def _write_case(tmp_path, name, case):
    path = tmp_path / f"{name}.json"
    if isinstance(case, str):
        path.write_text(case)
    else:
        path.write_text(json.dumps(case(_doc())))  # json writes NaN/Infinity literals as Python does
    return path


def _reference_dumps(tree) -> str:
    """The canonical text as the encoder writes :func:`model.to_document`: the definition model.dumps keeps."""
    doc = model.to_document(tree)
    cyls = doc.pop("cylinders")
    head = json.dumps(doc, indent=2, sort_keys=False, allow_nan=False)
    body = ",\n".join("    " + json.dumps(c, separators=(", ", ": "), allow_nan=False) for c in cyls)
    return head[:-2] + ',\n  "cylinders": [\n' + body + "\n  ]\n}\n"
