"""A run's labelled data as standard, self-describing datasets: ``learner-client export`` writes
Parquet (``export.py``), and ``imitation.py`` turns exported segments into imitation's trajectories.
The layout is in docs/data.md."""
