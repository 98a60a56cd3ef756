"""Point trackers, clip cutting and query grids, the inverse-dynamics model."""
