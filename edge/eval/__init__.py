"""``edge eval``: ground truth, a simulated Kinect v2, baselines, metrics and the quality report."""
