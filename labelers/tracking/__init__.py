"""Point tracking: clips and query grids, tracker backends behind a registry."""
