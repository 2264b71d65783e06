"""The agent's process: the SB3 loop, the recording and learned-reward environments, the callback
that talks to the feedback process, checkpoints, the stop on SIGTERM or SIGINT, and the evaluation
of a finished run's policy."""
