"""The torch stage: Depth Anything V2 models, predictors, training. Imports torch; never imported by the
core or by ``orchardgen --help``."""
