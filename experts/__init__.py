"""The experts floor: loading expert policies, their training recipes, training and shipping them,
and the model card. It stands on ``simulation`` (environments are made one way) and ``protocol``.
"""

from pathlib import Path

SHIPPED_EXPERT_DIR = Path(__file__).parent / "shipped"
"""The experts the project trained and ships (``oracle-ship-experts``): every answerer's default.
Defined here, not in ``loading``, so that a command's ``--help`` need not import SB3 and torch."""
