"""The ray-cast robot simulator: depth sensor, robot, ground truth, metrics, episodes; scenes in :mod:`.scenes`, the benchmark in :mod:`.bench`."""
