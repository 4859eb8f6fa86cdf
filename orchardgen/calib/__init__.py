"""The calibration study (numpy only): fitting α, β of a prediction set globally and per shot on train trees
(:mod:`.fit`), the preprocessing sweep (:mod:`.sweep`, on :mod:`.data`'s preprocessing) and box-anchor
strategies (:mod:`.anchor`). The streaming least squares is :mod:`orchardgen.lsq`; the frame pairs, metrics,
``orchardgen predictions eval``, provenance and prediction sets live in :mod:`orchardgen.depth`."""
