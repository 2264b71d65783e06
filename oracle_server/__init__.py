"""The simulated teacher: an answerer of all six feedback types with the paper's noise model,
standing on the ground truth of its environment and served over the network floor.
"""
