"""The words the stages share, each written once: label ids and masks, the per-pixel maps, device choices,
ImageNet statistics and exit codes.

Plain Python (no numpy, torch or bpy), so that the CLI's option lists, the render worker, the core and the
torch stages all read the same table.
"""

from __future__ import annotations

from dataclasses import dataclass

# ------------------------------------------------------------------------------------------------ labels

#: Class ids of the label images. Part of the data format.
LABELS = {"none": 0, "trunk": 1, "branch": 2, "spur": 3, "box": 4, "ground": 5, "trellis": 6, "other_trees": 7}
#: The tree's part kinds, in their canonical order; a kind's label id (``LABELS[kind]``) is also its code in a
#: tree model's ``kind`` array.
TREE_KINDS = ("trunk", "branch", "spur")
KIND_LABELS = {k: LABELS[k] for k in TREE_KINDS}
#: Masks by name, as sets of label ids ("tree" = trunk ∪ branch ∪ spur), in the order option lists show them.
MASKS = {"trunk": (LABELS["trunk"],), "tree": tuple(LABELS[k] for k in TREE_KINDS), "spur": (LABELS["spur"],),
         "branch": (LABELS["branch"],), "box": (LABELS["box"],)}
#: The masks a training sample carries (DA2 fine-tuning, refiners), in this order.
SAMPLE_MASKS = ("trunk", "tree", "spur", "box")
#: The masks a learner may be supervised or selected on (``all``, where a stage offers it: every pixel with a
#: surface).
TARGETS = ("trunk", "tree", "spur")

# ------------------------------------------------------------------------------------- per-pixel maps


@dataclass(frozen=True)
class PixelMap:
    """One per-pixel map of a frame's pruning ground truth: its name (the decoded key and the shard column),
    its EXR channel in ``<frame_id>.parts.exr``, the dtype it decodes to and is stored with in a shard (raw,
    little-endian), the dtype of its EXR channel, and the shard column's description."""

    name: str
    channel: str
    dtype: str  # numpy dtype name of the decoded map
    exr_dtype: str  # numpy dtype name of the EXR channel (OpenEXR holds uint32, half and float32)
    doc: str
    since: int = 3  # the shard schema version that added the column

    @property
    def raw(self) -> str:
        """The dtype of the shard's cell: little-endian ``dtype``."""
        return {"int32": "<i4", "float32": "<f4", "uint32": "<u4"}[self.dtype]


#: Every per-pixel map, in column order: the render worker writes them, the EXR writer and reader, the shard's
#: column table and rectify read this table. A new map is one line here and its computation
#: (:func:`orchardgen.trees.parts.frame_truth`).
PIXEL_MAPS = (
    PixelMap("part_ids", "part_id", "int32", "uint32",
             "raw little-endian int32, H·W values (zstd column): the id of the tree part each pixel shows (the"
             " `parts` record's id), 0 = no tree part; null in frames rendered without the tree"),
    PixelMap("cylinder_ids", "cylinder_id", "int32", "uint32",
             "raw little-endian int32, H·W values: 1 + the row of the cylinder in the tree model's `cylinders`"
             " (`DATA/trees/<tree_id>.json`), 0 elsewhere"),
    PixelMap("radius", "radius", "float32", "float32",
             "raw little-endian float32, H·W values: radius in metres of the cylinder surface the pixel shows"
             " (along its taper), 0 elsewhere"),
)
PIXEL_MAP_NAMES = tuple(m.name for m in PIXEL_MAPS)

# ------------------------------------------------------------------------------------------------ devices

#: Cycles GPU device types, in the order ``--render-device auto`` tries them (then the CPU).
CYCLES_GPU_TYPES = ("OPTIX", "CUDA", "HIP")
#: ``--render-device`` choices (Cycles).
RENDER_GPU_DEVICES = tuple(t.lower() for t in CYCLES_GPU_TYPES)
RENDER_DEVICES = ("auto", "cpu", *RENDER_GPU_DEVICES)

# ------------------------------------------------------------------------------------------------- images

#: ImageNet RGB mean and standard deviation (0..1 scale): the input normalisation of DINOv2 / DA2 encoders.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# --------------------------------------------------------------------------------------------- exit codes

#: A command that failed (some task or check did not pass).
EXIT_FAILED = 1
#: Bad input: one line ``orchardgen: error: <file or option>: <what>`` (:class:`orchardgen.errors.InputError`).
EXIT_INPUT = 2
#: A run stopped by SIGTERM after saving ``latest/`` (EX_TEMPFAIL, sysexits.h: try again; rerun with
#: ``--resume``).
EXIT_RESUMABLE = 75
