"""The depth-model stage: the predictor protocol (:mod:`.predictor`), prediction sets (:mod:`.predictions`),
tiled inference (:mod:`.tiling`), the ground truth ⋈ prediction join and frame pairs (:mod:`.join`,
:mod:`.pairs`), depth metrics (:mod:`.metrics`, :mod:`.by_part`), ``orchardgen predictions eval`` (:mod:`.evaluate`, with a
sensor's coverage: :mod:`.sensor_score`) and what a result was made from (:mod:`.provenance`). Core: numpy,
pyarrow, opencv; no torch."""
