"""The learner: an SB3 agent trained against reward models learned online from multi-type feedback.

It asks any answerer of the protocol (the simulated oracle or people) over Zenoh, without ever
waiting for an answer, and learns from whatever arrives.
"""
