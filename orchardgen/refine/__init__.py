"""Multi-view depth refinement (torch only): models and the view-group loader. Training, prediction and
the ablation sweep commands are not built yet."""
