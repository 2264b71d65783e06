"""What good behaviour is in each environment, in words a person judges by (shown on every page).

Each line paraphrases the environment's own reward (gymnasium's MuJoCo v5 docs, highway-env's
and Meta-World's): without it, "how good is this behaviour?" has no answer.
"""

from __future__ import annotations

TASK_GOALS: dict[str, str] = {
    "HalfCheetah-v5": "Run forward (to the right in the clip) as fast as possible; large joint efforts cost a little.",
    "Walker2d-v5": "Walk forward (to the right in the clip) as fast as possible without falling.",
    "Hopper-v5": "Hop forward (to the right in the clip) as fast as possible without falling.",
    "Swimmer-v5": "Swim forward (to the right in the clip) as fast as possible.",
    "Ant-v5": "Walk forward (along the x axis) as fast as possible, staying upright and healthy.",
    "Humanoid-v5": "Walk forward as fast as possible without falling.",
    "merge-v0": "Drive fast on the highway, make room for the cars merging in, and never crash.",
    "highway-fast-v0": "Drive fast, keep to the right-hand lanes where you can, and never crash.",
    "roundabout-v0": "Go through the roundabout quickly, keep to your lane, and never crash.",
    "sweep-into-v3": "Sweep the puck into the hole with the robot arm.",
}


def task_goal(env_id: str) -> str:
    return TASK_GOALS.get(env_id, "Judge the behaviour by the environment's own goal.")
