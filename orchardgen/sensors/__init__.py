"""Sensor depth: what a robot's stereo or time-of-flight camera would have measured, beside the perfect depth.

* :mod:`orchardgen.sensors.presets`: the sensor models' parameters (:class:`StereoSensor`,
  :class:`TofSensor`), the presets ``zed2i``, ``d435``, ``d405`` and ``azure_kinect_nfov`` with where each
  number comes from, custom values from a TOML ``[sensor]`` table or ``--param KEY=VALUE``;
* :mod:`orchardgen.sensors.stereo`: passive stereo on a dataset's stereo rigs (OpenCV's semi-global matcher
  on the rendered RGB, disparity → planar depth in the left camera, baseline and focal length from the
  frames' own K and poses);
* :mod:`orchardgen.sensors.tof`: time of flight from the rendered depth (range noise σ(r), flying pixels at
  depth discontinuities, dropout on dark or grazing surfaces and out of range);
* :mod:`orchardgen.sensors.run`: the post-pass over a dataset's shards that writes a sensor's depth as a
  metric prediction set (``DATA/predictions/<name>/``, holes as NaN, the sensor in its manifest, previews of a
  few frames in its ``preview/``);
* :mod:`orchardgen.depth.sensor_score` (beside ``predictions eval``): coverage and the RMSE over measured pixels.

Noise is seeded per frame (:func:`orchardgen.sensors.presets.frame_rng`): the same seed and frame give the
same measurement. numpy and OpenCV only (no bpy, no torch).
"""
