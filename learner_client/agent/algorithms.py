"""The learner's SB3 algorithms: PPO whose run is as long as asked, and SAC as SB3 has it.

SB3's PPO collects rollouts of ``n_steps`` per environment, so ``learn(20_000)`` with 4 x 2048-step
rollouts takes 24,576 steps (three whole rollouts). ``ExactLengthPPO`` cuts the last rollout to the
steps left and updates on it as on any other (with the same epochs and minibatch size), so a run
takes the steps it was given, to a multiple of ``n_envs`` (all environments step together). SAC
already stops within one step of every environment (``train_freq`` of one step, SB3's default).
"""

from __future__ import annotations

from stable_baselines3 import PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv

from experts.loading import ALGORITHMS


class ExactLengthPPO(PPO):
    """PPO whose last rollout holds only the steps left to ``learn``'s total (``n_steps`` is unchanged:
    a later ``learn`` call, e.g. a resumed run, collects whole rollouts again)."""

    def collect_rollouts(
        self, env: VecEnv, callback: BaseCallback, rollout_buffer: RolloutBuffer, n_rollout_steps: int
    ) -> bool:
        left = -(-(self._total_timesteps - self.num_timesteps) // env.num_envs)  # steps per environment
        wanted = max(1, min(n_rollout_steps, left))
        if wanted != self.rollout_buffer.buffer_size:
            # train() reads self.rollout_buffer: the resized buffer is the one it updates on
            self.rollout_buffer = self._rollout_buffer_of(wanted)
        return super().collect_rollouts(env, callback, self.rollout_buffer, wanted)

    def _rollout_buffer_of(self, steps: int) -> RolloutBuffer:
        """A buffer like SB3's own (``_setup_model``), of ``steps`` per environment."""
        assert self.rollout_buffer_class is not None  # set by _setup_model
        return self.rollout_buffer_class(
            steps,
            self.observation_space,  # type: ignore[arg-type]
            self.action_space,
            device=self.device,
            gamma=self.gamma,
            gae_lambda=self.gae_lambda,
            n_envs=self.n_envs,
            **self.rollout_buffer_kwargs,
        )


def algorithm_class(name: str) -> type[BaseAlgorithm]:
    """The class a learner run trains with: ``ExactLengthPPO`` for ppo, else the experts' (``sac``).

    Raises:
        ValueError: an algorithm the learner does not know.
    """
    if name == "ppo":
        return ExactLengthPPO
    if name not in ALGORITHMS:
        raise ValueError(f"the learner trains {', '.join(ALGORITHMS)}, got {name!r}")
    return ALGORITHMS[name]
