"""Ground truth of one environment that any answerer may use, without a simulated teacher: replay
of segments for their true rewards, expert and random rollouts in worker processes, the rating
calibration set and the k-means clusters of (state, action) pairs.
"""
