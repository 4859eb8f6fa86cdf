"""Multi-view depth refinement (torch only): models, the view-group loader, training, prediction, sweep."""
