"""Runs of the model: the batch simulator, recording (MCAP), replay, metrics, figures and the
`avic` command line (no ROS import outside nodes/: plant_sim, recorder, replayer)."""
