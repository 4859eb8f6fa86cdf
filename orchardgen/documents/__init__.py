"""The typed documents one stage writes and another reads (:class:`orchardgen.document.Document`), one module each:

* :mod:`.calibration`: ``calib.json`` of ``calibrate fit`` (read by ``predictions calibrate`` and the refiners' ``--calib``);
* :mod:`.sweep`: ``best.json`` of ``calibrate sweep`` (read by ``calibrate fit --best``, ``calibrate anchors --best``
  and the study's tables);
* :mod:`.anchors`: the ``calibrate anchors`` result (the study's tables);
* :mod:`.evaluation`: an ``predictions eval`` report (the study's tables);
* :mod:`.predictions`: a prediction set's ``predictions.json`` (:mod:`orchardgen.depth.predictions`).

Each module's class is the one place its file is written, read and checked: a renamed or missing key is a
one-line error naming the file and the key. Their shared parts (preprocessing, RMSE scores) are in
:mod:`.parts`.
"""
