"""The feedback process: the segment pool, the planner that chooses what to ask, the dispatcher that
asks answerers over Zenoh, the SQLite log of queries, and the held-out evaluation."""
