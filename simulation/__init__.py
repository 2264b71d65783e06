"""The simulation floor: the project's environments, made one way everywhere, with exact restore.

Segments carry the simulator state they start from (``protocol.SimState``); a simulator here
restores it bit for bit, replays the segment's actions and computes the true rewards. Everything
above (experts, ground truth, the oracle, the learner, the labelling server) steps environments
through this package. It imports ``protocol`` and nothing else of the project.
"""
