"""Scene recipes written for the paper-protocol tests: the test scene with the given camera-set kinds."""

import json


SCENE = """schema = "orchardgen.scene/1"
name = "{name}"
[render]
resolution = [320, 240]
samples = 1
[trellis]
enabled = false
[tree]
tilt_deg = 17.143
toward_camera = true
kinds = {kinds}
[box]
frame_position = [0.444, 0.650]
material = "noisy_metal"
[camera_sets.front]
[[camera_sets.front.shots]]
type = "levels"
heights = [0.6]
distance = 2.0
[camera_sets.oblique]
[[camera_sets.oblique.shots]]
type = "arc"
heights = [0.5, 0.9]
poses = 3
half_angle_deg = 35.0
distance = 1.6
offset_max = 0.2
offset_mode = "away"
stereo_baseline = 0.1
stereo_centre = true
[camera_sets.normal]
[[camera_sets.normal.shots]]
type = "arc"
heights = [0.6]
poses = 2
half_angle_deg = 40.0
distance = 1.6
offset_max = 0.3
offset_mode = "row_normal"
[camera_sets.boxed]
box = true
[[camera_sets.boxed.shots]]
type = "levels"
heights = [0.7]
distance = 1.5
orientation = "reference"
"""


def _scene(tmp, name, kinds):
    p = tmp / f"{name}.toml"
    p.write_text(SCENE.format(name=name, kinds=json.dumps(kinds)))
    return p
