"""``orchardgen predictions sensor``: a stereo or time-of-flight camera's depth of a dataset's frames, as a
metric prediction set."""

from __future__ import annotations

import click

from orchardgen.commands.types import data_argument


def sensor_options(f):
    """The sensor, its parameters, the frames it measures and its noise seed."""
    f = click.option("--seed", type=click.IntRange(0, 2 ** 63 - 1), default=0, show_default=True,
                     help="Noise seed (each frame's noise is drawn from it, the frame and the sensor's name).")(f)
    f = click.option("--camera-set", "camera_sets", multiple=True,
                     help="Only these camera sets (repeatable; position ranges such as cam[0:4] allowed).")(f)
    f = click.option("--split", default=None, help="Only this split (default: every split).")(f)
    f = click.option("--param", "params", multiple=True, metavar="KEY=VALUE",
                     help="Override one of the sensor's parameters (repeatable), e.g. --param block_size=7.")(f)
    f = click.option("--sensor", required=True, metavar="PRESET|FILE.toml",
                     help="zed2i, d435, d405 (stereo), azure_kinect_nfov (time of flight), or a TOML file with a"
                          " [sensor] table.")(f)
    return f


def run(data, sensor, name, params, split, camera_sets, seed) -> None:
    from orchardgen.sensors import presets
    from orchardgen.sensors.run import make_set

    s = presets.resolve(sensor, params)
    doc = make_set(data, s, s.name if name is None else name, split, camera_sets, seed)
    rec = doc["sensor"]
    click.echo(f"wrote prediction set {doc['name']} ({rec['type']} sensor {rec['name']}): {rec['frames_measured']}"
               f" frames measured ({rec['measured']}), {100 * rec['valid_fraction']:.1f} % of their pixels with a"
               f" measurement; {len(doc['missing'])} dataset frames without one")
    for r in rec.get("rigs") or []:
        at = f" (matched at {r['matched_at'][0]}x{r['matched_at'][1]}, f {r['matched_focal_px']:.1f} px)" \
            if r.get("matched_at") and r["matched_focal_px"] != r["focal_px"] else ""
        click.echo(f"  rig f {r['focal_px']:.1f} px{at}, baseline {r['baseline_m']:.4g} m: disparities"
                   f" {r['min_disparity']}..{r['min_disparity'] + r['num_disparities']} px (nearest depth"
                   f" {r['nearest_depth_m']:.3g} m), {r['pairs']} pairs")


@click.command("sensor")
@data_argument
@click.option("--name", default=None, help="Name of the new prediction set (default: the sensor's name).")
@sensor_options
def sensor_cmd(data, name, sensor, params, split, camera_sets, seed) -> None:
    """What a stereo or ToF camera would have measured: DATA/predictions/NAME/ (NaN = no measurement)."""
    run(data, sensor, name, params, split, camera_sets, seed)
