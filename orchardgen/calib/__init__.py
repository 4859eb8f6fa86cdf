"""The calibration study: streaming least squares, preprocessing sweep, box-anchor strategies (numpy only)."""
