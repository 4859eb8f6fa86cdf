"""Sensor parameters, the named presets and where every number comes from.

A sensor is a :class:`StereoSensor` (passive stereo through OpenCV's semi-global matcher) or a
:class:`TofSensor` (amplitude-modulated time of flight). :func:`resolve` turns what a user gives into one:

* a preset name (``zed2i``, ``d435``, ``d405``, ``azure_kinect_nfov``), or
* a TOML file with a ``[sensor]`` table: ``preset = "zed2i"`` (its values as defaults) or ``type = "stereo"`` /
  ``"tof"`` (the class defaults), then any field below, e.g. ``block_size = 7``;

and ``--param KEY=VALUE`` overrides on top (TOML values; a bare word is a string). Unknown keys and bad values
are one-line :class:`~orchardgen.errors.InputError`\\ s naming the file (or ``--param``) and the key.

**What the presets are.** The vendors' matchers are proprietary (the ZED SDK's depth modes are neural or
undisclosed; RealSense's D4 vision processor runs its own hardware matcher), so a stereo preset is *the
camera's geometry and range* (baseline, depth range, disparity search) *with OpenCV's SGBM* in place of the
vendor's matcher, on the rendered images at the dataset's resolution. The baseline and focal length used are
always the rig's own (from the frames' K and poses); the preset's ``baseline_m`` is the real camera's, and a
rig whose baseline differs by more than ``baseline_tolerance`` is reported (its depth noise is then that of a
rig with the rendered baseline). :data:`SOURCES` says, for every preset and field, whether a number is from
the vendor's documentation (and which) or a modelling choice.
"""

from __future__ import annotations

import dataclasses
import tomllib
import zlib
from dataclasses import dataclass, fields

import numpy as np

from orchardgen.config import Table, fill, opt
from orchardgen.errors import InputError

SGBM_MODES = ("sgbm", "hh", "3way", "hh4")


@dataclass(frozen=True)
class StereoSensor:
    """Passive stereo: OpenCV ``StereoSGBM`` on the grey left/right images of a rectified rig."""

    name: str = opt("custom_stereo", doc="name recorded with the measurements")
    baseline_m: float = opt(0.12, lo=0, lo_open=True, hi=5.0,
                            doc="the real camera's baseline (m); the rig's own baseline is what is used")
    baseline_tolerance: float = opt(0.05, lo=0, hi=10.0,
                                    doc="relative difference of the rig's baseline to baseline_m that is reported")
    min_depth_m: float = opt(0.3, lo=0, lo_open=True, hi=100.0, doc="nearest depth searched (m; sets the"
                             " disparity range)")
    max_depth_m: float = opt(20.0, lo=0, lo_open=True, hi=1000.0, doc="farther measurements are dropped (m)")
    max_disparities: int = opt(256, lo=16, hi=2048,
                               doc="cap on SGBM numDisparities (rounded up to a multiple of 16)")
    block_size: int = opt(5, lo=1, hi=31, doc="SGBM blockSize (odd)")
    p1: float = opt(8.0, lo=0, hi=1000.0, doc="SGBM P1 = p1 · block_size² (one grey channel)")
    p2: float = opt(32.0, lo=0, hi=4000.0, doc="SGBM P2 = p2 · block_size² (> P1)")
    uniqueness_ratio: int = opt(10, lo=0, hi=100, doc="SGBM uniquenessRatio (%)")
    speckle_window: int = opt(100, lo=0, hi=100000, doc="SGBM speckleWindowSize (px; 0 = off)")
    speckle_range: int = opt(2, lo=0, hi=64, doc="SGBM speckleRange (disparity px)")
    pre_filter_cap: int = opt(63, lo=1, hi=63, doc="SGBM preFilterCap")
    lr_check: bool = opt(True, doc="left-right consistency check (SGBM disp12MaxDiff)")
    lr_max_diff_px: int = opt(1, lo=0, hi=64, doc="largest left-right disparity difference kept (px)")
    mode: str = opt("sgbm", choices=SGBM_MODES, doc="SGBM mode: sgbm (5 paths), hh (8 paths), 3way, hh4")
    image_noise_dn: float = opt(1.0, lo=0, hi=64.0,
                                doc="σ of Gaussian noise added to each 8-bit grey image before matching (seeded)")
    native_focal_px: float = opt(0.0, lo=0, hi=20000.0, doc="the real camera's focal length (px) at its depth"
                                 " resolution: a rig with a longer one is matched on images resampled to it (0 = the"
                                 " dataset's resolution)")
    smallest_mode: tuple[int, int] = opt((0, 0), lo=0, hi=8192, doc="the camera's smallest depth mode (width,"
                                         " height px): a frame narrower than it is matched on its pairs resampled"
                                         " up to that width (the frame's field of view kept) and the depth"
                                         " resampled back, never at a resolution the camera has not ([0, 0]: none)")
    edge_erosion_px: int = opt(1, lo=0, hi=16, doc="holes within this many (matching) pixels of a hole or of a"
                               " disparity jump: the cameras' confidence filtering at depth edges")
    edge_jump_px: float = opt(1.0, lo=0, lo_open=True, hi=2048.0, doc="a disparity step between neighbours larger"
                              " than this (px) is a depth edge")
    texture_threshold: float = opt(1.0, lo=0, hi=255.0,
                                   doc="holes where the block's mean |horizontal gradient| (8-bit steps per px) is"
                                       " below this (keep it above ≈0.56·image_noise_dn)")

    kind = "stereo"

    def config_check(self, t: Table):
        if self.block_size % 2 == 0:
            t.fail("block_size", f"must be odd, got {self.block_size}")
        if not self.p2 > self.p1:
            t.fail("p2", f"must be > p1 ({self.p1:g}), got {self.p2:g}")
        if not self.max_depth_m > self.min_depth_m:
            t.fail("max_depth_m", f"must be > min_depth_m ({self.min_depth_m:g}), got {self.max_depth_m:g}")
        if (self.smallest_mode[0] > 0) != (self.smallest_mode[1] > 0):
            t.fail("smallest_mode", f"must be [width, height] (both > 0) or [0, 0], got {list(self.smallest_mode)}")


@dataclass(frozen=True)
class TofSensor:
    """Amplitude-modulated continuous-wave time of flight, from the rendered depth (see :mod:`.tof`)."""

    name: str = opt("custom_tof", doc="name recorded with the measurements")
    min_range_m: float = opt(0.5, lo=0, hi=100.0, doc="nearer surfaces give no measurement (m)")
    max_range_m: float = opt(3.86, lo=0, lo_open=True, hi=1000.0, doc="farther surfaces give no measurement (m)")
    sigma_ref_m: float = opt(0.017, lo=0, hi=1.0, doc="range noise σ (m) at sigma_ref_range_m")
    sigma_ref_range_m: float = opt(3.86, lo=0, lo_open=True, hi=1000.0, doc="range (m) where σ = sigma_ref_m")
    sigma_exponent: float = opt(2.0, lo=0, hi=4.0, doc="σ(r) = sigma_ref_m · (r / sigma_ref_range_m)^exponent")
    sigma_floor_m: float = opt(0.0, lo=0, hi=1.0, doc="σ never below this (m)")
    edge_threshold_m: float = opt(0.05, lo=0, lo_open=True, hi=100.0,
                                  doc="a neighbour this much farther or nearer (range, m) is another surface")
    footprint_px: int = opt(1, lo=1, hi=8, doc="a pixel's footprint reaches this many pixels around it")
    flying_fraction: float = opt(1.0, lo=0, hi=1, doc="share of the pixels at a depth edge that mix two surfaces")
    min_amplitude: float = opt(0.1, lo=0, hi=1000.0, doc="relative return amplitude below which a pixel drops out")
    reflectance_ref: float = opt(0.18, lo=0, lo_open=True, hi=1.0,
                                 doc="linear luminance that, facing the camera at max_range_m, has amplitude 1")
    random_dropout: float = opt(0.0, lo=0, hi=1, doc="extra share of pixels dropped at random")

    kind = "tof"

    def config_check(self, t: Table):
        if not self.max_range_m > self.min_range_m:
            t.fail("max_range_m", f"must be > min_range_m ({self.min_range_m:g}), got {self.max_range_m:g}")

    def sigma(self, r: np.ndarray) -> np.ndarray:
        """Range noise σ (m) at range ``r`` (m)."""
        r = np.asarray(r, dtype=np.float64)
        return np.maximum(self.sigma_ref_m * (r / self.sigma_ref_range_m) ** self.sigma_exponent, self.sigma_floor_m)


Sensor = StereoSensor | TofSensor
CLASSES = {"stereo": StereoSensor, "tof": TofSensor}

_OPENCV = ("OpenCV StereoSGBM documentation (P1 = 8·cn·blockSize², P2 = 32·cn·blockSize²; uniquenessRatio 5–15,"
           " speckleWindowSize 50–200, speckleRange 1–2 'normally good enough'); a modelling choice within them")
_CHOICE = "modelling choice (not a vendor number)"
_CAP = "modelling choice: bounds the matcher's cost; the effective nearest depth is f·b/numDisparities"
_NOISE = "modelling choice: about one 8-bit step of read/shot noise in good light"
_STEREOLABS = "Stereolabs ZED SDK documentation, 'Depth Settings': ZED 2i wide (2.1 mm) max depth range 0.3–20 m"
_ZED_BASE = "Stereolabs ZED 2i datasheet: 120 mm baseline"
_INTEL = ("Intel RealSense D400 series datasheet and 'Tuning depth cameras for best performance' (Grunnet-Jepsen,"
          " Sweetser, Woodfill): MinZ = f·B/126, the D4 vision processor's 126-px disparity search")
_INTEL_MODES = ("Intel RealSense D400 series datasheet, depth stream resolutions: 1280x720 down to 424x240 (the"
                " smallest standard depth mode)")
_KINECT = "Microsoft, Azure Kinect DK hardware specification, depth camera NFOV unbinned (640×576, 75°×65°)"

PRESETS: dict[str, Sensor] = {
    "zed2i": StereoSensor(name="zed2i", baseline_m=0.12, min_depth_m=0.3, max_depth_m=20.0, max_disparities=256,
                          block_size=5, uniqueness_ratio=10, speckle_window=100, speckle_range=2,
                          smallest_mode=(672, 376)),
    # Emitter off: the D435's IR projector adds a dot pattern that gives texture to near, plain surfaces; this
    # preset models the pattern-free passive mode (projector off, or far/sunlit scenes it does not reach).
    "d435": StereoSensor(name="d435", baseline_m=0.05, min_depth_m=0.1, max_depth_m=10.0, max_disparities=128,
                         block_size=7, uniqueness_ratio=10, speckle_window=100, speckle_range=2,
                         smallest_mode=(424, 240)),
    "d405": StereoSensor(name="d405", baseline_m=0.018, min_depth_m=0.07, max_depth_m=0.5, max_disparities=128,
                         block_size=5, uniqueness_ratio=10, speckle_window=100, speckle_range=2,
                         smallest_mode=(424, 240)),
    "azure_kinect_nfov": TofSensor(name="azure_kinect_nfov", min_range_m=0.5, max_range_m=3.86, sigma_ref_m=0.017,
                                   sigma_ref_range_m=3.86, sigma_exponent=2.0),
}

_STEREO_COMMON = {
    "name": "the preset's name", "baseline_tolerance": _CHOICE, "block_size": _OPENCV, "p1": _OPENCV,
    "p2": _OPENCV, "uniqueness_ratio": _OPENCV, "speckle_window": _OPENCV, "speckle_range": _OPENCV,
    "pre_filter_cap": "OpenCV's largest preFilterCap (63); a modelling choice",
    "lr_check": "modelling choice: real stereo cameras drop left-right inconsistent matches",
    "lr_max_diff_px": _OPENCV, "mode": _OPENCV, "image_noise_dn": _NOISE,
    "native_focal_px": "(W/2)/tan(HFOV/2) of the camera's depth stream, see the preset's entry",
    "edge_erosion_px": "modelling choice, like the cameras' confidence filters that remove depth at edges (the ZED"
                       " SDK's confidence threshold 'removes points on edges'; RealSense's neighbour/second-peak"
                       " thresholds): one sensor pixel",
    "edge_jump_px": _CHOICE,
    "texture_threshold": "modelling choice, like the cameras' own texture tests (RealSense advanced mode's texture"
                         " count/difference thresholds, the ZED SDK's texture confidence threshold): above the"
                         " ≈0.56 steps/px that image_noise_dn = 1 alone gives a plain sky",
}

#: Where each preset number comes from: ``SOURCES[preset][field]``.
SOURCES: dict[str, dict[str, str]] = {
    "zed2i": {**_STEREO_COMMON, "baseline_m": _ZED_BASE, "min_depth_m": _STEREOLABS, "max_depth_m": _STEREOLABS,
              "max_disparities": _CAP,
              "smallest_mode": "Stereolabs ZED 2i datasheet / ZED SDK video modes: 2208x1242, 1920x1080, 1280x720 and"
                               " VGA 672x376 (the smallest)"},
    "d435": {**_STEREO_COMMON, "baseline_m": "Intel RealSense D400 series datasheet: D435 baseline 50 mm",
             "min_depth_m": "lower bound only: the 128-disparity search sets the nearest depth (MinZ = f·B/126, "
                            + _INTEL + ")",
             "max_depth_m": "Intel RealSense D400 series datasheet: D435 range up to about 10 m (depends on"
                            " calibration, scene and light)",
             "max_disparities": "128: " + _INTEL + " (rounded up to OpenCV's multiple of 16)",
             "smallest_mode": _INTEL_MODES,
             "block_size": "modelling choice (7, a larger window for the lower-contrast IR-like images)"},
    "d405": {**_STEREO_COMMON, "baseline_m": "Intel RealSense D405 datasheet (D401 module): 18 mm baseline",
             "min_depth_m": "Intel RealSense D405 datasheet: ideal range 7–50 cm (Min-Z 70 mm at 848×480)",
             "max_depth_m": "Intel RealSense D405 datasheet: the ideal range's far end, 50 cm (the camera reports"
                            " farther depth with quickly growing error: raise max_depth_m to keep it)",
             "max_disparities": "128: " + _INTEL, "smallest_mode": _INTEL_MODES},
    "azure_kinect_nfov": {
        "name": "the preset's name",
        "min_range_m": _KINECT + ": operating range 0.5–3.86 m",
        "max_range_m": _KINECT + ": operating range 0.5–3.86 m",
        "sigma_ref_m": _KINECT + ": random error std ≤ 17 mm; placed at the far end of the range (a bound, not a fit)",
        "sigma_ref_range_m": "the far end of the operating range (" + _KINECT + ")",
        "sigma_exponent": "modelling choice: the return falls as 1/r², and with ambient light dominating the shot"
                          " noise σ ∝ 1/amplitude ∝ r² (1 for signal-limited noise)",
        "sigma_floor_m": _CHOICE, "edge_threshold_m": _CHOICE,
        "footprint_px": "modelling choice: a pixel's light mixes with its 8 neighbours' surfaces",
        "flying_fraction": _CHOICE,
        "min_amplitude": "modelling choice: the depth engine invalidates pixels whose IR return is too weak (" + _KINECT
                         + "; the threshold itself is not published)",
        "reflectance_ref": "modelling choice: 18 % grey (the rendered linear luminance stands in for NIR reflectance)",
        "random_dropout": _CHOICE,
    },
}


def preset_names() -> tuple[str, ...]:
    return tuple(PRESETS)


def params(sensor: Sensor) -> dict:
    """The sensor's fields as plain JSON values, with its ``type``."""
    return {"type": sensor.kind, **{f.name: getattr(sensor, f.name) for f in fields(sensor)}}


def _value(text: str):
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare word: a string (mode=hh)


def from_table(t: Table) -> Sensor:
    """A sensor from a ``[sensor]`` table (see the module docstring); unknown keys are an error."""
    preset = t.str("preset", None, choices=preset_names()) if t.has("preset") else None
    if preset is not None:
        base = PRESETS[preset]
        if t.has("type") and t.str("type", choices=tuple(CLASSES)) != base.kind:
            t.fail("type", f"preset {preset!r} is a {base.kind} sensor, got {t.raw('type')!r}")
    else:
        base = CLASSES[t.str("type", choices=tuple(CLASSES))]()
    sensor = fill(type(base), t, base=base)
    t.done()
    return sensor


def resolve(sensor: str, overrides=()) -> Sensor:
    """``sensor`` (a preset name or a TOML file with a ``[sensor]`` table) with ``overrides``
    (``"KEY=VALUE"`` strings) applied."""
    if sensor in PRESETS:
        out = PRESETS[sensor]
    elif sensor.endswith(".toml"):
        t = Table.load(sensor)
        sub = t.sub("sensor", required=True)
        out = from_table(sub)
        t.done()
    else:
        raise InputError(f"--sensor: must be one of {', '.join(PRESETS)} or a .toml file with a [sensor] table,"
                         f" got {sensor!r}")
    given = {}
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise InputError(f"--param: must be KEY=VALUE, got {item!r}")
        if key in ("type", "preset"):
            raise InputError(f"--param: {key}: choose the sensor with --sensor")
        given[key] = _value(text.strip())
    if given:
        t = Table(given, "--param")
        out = fill(type(out), t, base=out)
        t.done()
    return out


def with_name(sensor: Sensor, name: str | None) -> Sensor:
    return sensor if name is None else dataclasses.replace(sensor, name=name)


def frame_rng(seed: int, frame_id: str, sensor_name: str) -> np.random.Generator:
    """The noise of one frame's measurement: seeded by the run's seed, the frame and the sensor's name."""
    key = (zlib.crc32(frame_id.encode()), zlib.crc32(sensor_name.encode()))
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=key))
