"""The network floor: the Zenoh edge both sides share, free of gym and torch.

``answerer`` serves a feedback source (the oracle, people) on the protocol's keys; ``asker`` is the
client that learners and tools ask with; ``zenoh_config`` keeps sessions where they are told;
``server_cli`` is the command-line skeleton of both servers; ``processes`` starts, awaits and stops a
server process (demos, benchmarks and tests use the same harness). It imports only ``protocol``.
"""
