"""The data a run leaves: the dataset format, the one preparation of readings, subsets, file writing."""
