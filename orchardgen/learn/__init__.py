"""The training skeleton shared by the three learners (DA2 fine-tuning, the refiners, self-supervised depth).

* :mod:`.loop`: the one loop (:func:`~.loop.fit`), its :class:`~.loop.State` and the :class:`~.loop.Learner`
  a stage fills in (model, batches, loss, validation);
* :mod:`.run`: the run folder's layout, its typed documents (``run_config.json``, ``summary.json``) and the
  resume policy;
* :mod:`.logs`: the progress line, ``steps.jsonl`` / ``epochs.jsonl`` and TensorBoard;
* :mod:`.checkpoint`: ``latest/`` without pickle, swapped in by renames; SIGTERM as a request;
* :mod:`.predict`: a run's predictions through the prediction-set writer.

torch is imported by the modules that need it, never by this package's ``__init__``; the skeleton imports none
of the stages it serves.
"""
