"""The learner's environments: recorded segments replay exactly on the oracle's own simulator, the
learned reward scores the pair the agent acted on, and the replay buffer is relabelled as the env
saw it."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import SAC
from stable_baselines3.common.vec_env import DummyVecEnv

from learner_client.agent.callback import relabel_replay_buffer
from learner_client.agent.envs import LearnedRewardVecEnv, RecordingEnv
from learner_client.reward.joint import JointReward
from learner_client.segments import RecordedSegment, SegmentPool, random_rollout_from
from protocol import Backend, FeedbackType
from simulation.simulators import make_simulator, replay
from tests.support import TEST_ENV
from tests.support.rewards import exact_joint_reward, linear_snapshot, on_feature, recorded

HIGHWAY_ENV = "highway-fast-v0"
TOLERANCE = {"rtol": 1e-5, "atol": 1e-5}
"""The oracle's replay tolerance."""
RATING = FeedbackType.RATING


# --- recording ---------------------------------------------------------------------------------


class Episode:
    """What the agent saw and did in one episode of a ``RecordingEnv``."""

    def __init__(self, phase: int, first_obs: np.ndarray) -> None:
        self.phase = phase
        self.observations = [first_obs]
        self.actions: list[Any] = []
        self.rewards: list[float] = []
        self.segments: list[RecordedSegment] = []
        self.ended = False


def run_episodes(
    env: RecordingEnv, segments: list[RecordedSegment], policy: Any, n_episodes: int, max_steps: int = 10_000
) -> list[Episode]:
    """Play ``n_episodes`` with ``policy(obs, t)``, filing each recorded segment under its episode."""
    episodes: list[Episode] = []
    steps = 0
    for _ in range(n_episodes):
        obs, _ = env.reset()
        episode = Episode(env._phase, obs)  # the phase is drawn at reset; nothing else reveals it
        done_before = len(segments)
        while True:
            action = policy(obs, len(episode.actions))
            obs, reward, terminated, truncated, _ = env.step(action)
            episode.actions.append(action)
            episode.rewards.append(reward)
            episode.observations.append(obs)
            steps += 1
            episode.ended = terminated or truncated
            if episode.ended or steps >= max_steps:
                break
        episode.segments = segments[done_before:]
        episodes.append(episode)
    return episodes


def expected_segments(episode: Episode, segment_length: int, min_length: int) -> list[tuple[int, int]]:
    """(start, length) of the segments an episode yields: every ``segment_length`` steps from its phase;
    a remainder cut by the episode's end only if it has ``min_length`` steps (none if it has not ended)."""
    result = []
    for start in range(episode.phase, len(episode.actions), segment_length):
        steps = min(segment_length, len(episode.actions) - start)
        if steps == segment_length or (episode.ended and steps >= min_length):
            result.append((start, steps))
    return result


def check_recording(episodes: list[Episode], env_id: str, segment_length: int, min_length: int) -> None:
    """Every segment is where it should be, holds what the agent saw and did, and replays exactly on a
    fresh oracle simulator with the rewards the env gave."""
    oracle = make_simulator(env_id)
    try:
        for e, episode in enumerate(episodes):
            got = [(s.episode_step, len(s.segment)) for s in episode.segments]
            assert got == expected_segments(episode, segment_length, min_length), e
            for recording in episode.segments:
                t, n = recording.episode_step, len(recording.segment)
                segment = recording.segment
                assert segment.start.elapsed_steps == t
                np.testing.assert_array_equal(segment.observations, np.stack(episode.observations[t : t + n]))
                np.testing.assert_array_equal(segment.actions, np.stack(episode.actions[t : t + n]))
                np.testing.assert_array_equal(recording.true_rewards, episode.rewards[t : t + n])
                rewards = replay(oracle, segment, **TOLERANCE)  # raises if it does not replay
                np.testing.assert_allclose(rewards, recording.true_rewards, rtol=1e-9, atol=1e-12)
    finally:
        oracle.close()


def test_hopper_segments_start_at_random_phases_and_replay_exactly() -> None:
    segments: list[RecordedSegment] = []
    env = RecordingEnv(TEST_ENV, segment_length=10, sink=segments.append, seed=3, min_length=4)
    env.action_space.seed(0)
    episodes = run_episodes(env, segments, lambda obs, t: env.action_space.sample(), n_episodes=25)
    env.close()
    check_recording(episodes, TEST_ENV, segment_length=10, min_length=4)
    # Not only at reset: the phases vary, and many segments start mid-episode.
    assert len({e.phase for e in episodes}) >= 5
    assert sum(s.episode_step > 0 for s in segments) > len(segments) / 2
    # Random Hopper episodes end early: some remainders are kept, some are too short and dropped.
    lengths = [len(s.segment) for s in segments]
    assert any(4 <= n < 10 for n in lengths) and min(lengths) >= 4
    dropped = [(len(e.actions) - e.phase) % 10 for e in episodes if len(e.actions) > e.phase]
    assert any(0 < r < 4 for r in dropped)
    assert all(s.segment.start.backend is Backend.MUJOCO for s in segments)
    assert all(s.segment.actions.dtype == np.float64 and s.segment.actions.shape[1:] == (3,) for s in segments)


@pytest.mark.slow  # about 10 s: highway-env steps take 20 ms, and each replay re-runs the episode's history
def test_highway_segments_of_discrete_actions_replay_exactly() -> None:
    """highway-env restores by reset seed and action history: the recorded start must know both."""
    segments: list[RecordedSegment] = []
    env = RecordingEnv(HIGHWAY_ENV, segment_length=6, sink=segments.append, seed=1, min_length=3)
    rng = np.random.default_rng(0)

    def policy(obs: np.ndarray, t: int) -> Any:  # slowing down outlives the 30-step duration; vary the types
        return [np.int64(4), 4, np.array(int(rng.integers(5)))][t % 3]

    episodes = run_episodes(env, segments, policy, n_episodes=2, max_steps=60)
    env.close()
    assert segments, "nothing recorded"
    check_recording(episodes, HIGHWAY_ENV, segment_length=6, min_length=3)
    for recording in segments:
        start = recording.segment.start
        assert start.backend is Backend.HIGHWAY and start.reset_seed is not None
        assert start.action_history is not None and len(start.action_history) == recording.episode_step
        assert recording.segment.actions.dtype == np.int64 and recording.segment.actions.ndim == 1
    assert len({s.segment.start.reset_seed for s in segments}) == 2  # each episode its own, drawn by the env


def test_recording_follows_its_seed() -> None:
    def record(seed: int) -> list[tuple[int, int, bytes]]:
        segments: list[RecordedSegment] = []
        env = RecordingEnv(TEST_ENV, segment_length=8, sink=segments.append, seed=seed)
        env.action_space.seed(1)
        run_episodes(env, segments, lambda obs, t: env.action_space.sample(), n_episodes=6)
        env.close()
        return [(s.episode_step, len(s.segment), s.segment.observations.tobytes()) for s in segments]

    assert record(5) == record(5)
    assert record(5) != record(6)


def test_recording_env_arguments_are_checked() -> None:
    env = RecordingEnv(TEST_ENV, segment_length=50, sink=lambda s: None)
    assert env.min_length == 10  # a fifth of a segment by default
    env.close()
    for kwargs in ({"segment_length": 0}, {"segment_length": 1001}, {"min_length": 0}, {"min_length": 11}):
        arguments: dict[str, Any] = {"segment_length": 10, **kwargs}
        with pytest.raises(ValueError):
            RecordingEnv(TEST_ENV, sink=lambda s: None, **arguments)


# --- the segment pool ----------------------------------------------------------------------------


def test_pool_holds_out_every_nth_segment_and_keeps_the_latest() -> None:
    pool = SegmentPool(capacity=50, holdout_every=10, holdout_capacity=4)
    segments = [recorded(np.full((3, 3), i, dtype=np.float64), step=i) for i in range(100)]
    for s in segments:
        pool.add(s)
    assert pool.recorded == 100
    held_out = [s.episode_step for s in pool.held_out_snapshot()]
    assert held_out == [69, 79, 89, 99]  # the 10th, 20th, ... recorded: the latest 4 of them
    candidates = [s.episode_step for s in pool.snapshot()]
    assert candidates == [i for i in range(100) if (i + 1) % 10][-50:]  # oldest first, none held out
    observations, actions = pool.recent_pairs(n_segments=2)
    assert observations.shape == (6, 3) and actions.shape == (6, 2)
    np.testing.assert_array_equal(observations[:, 0], [97, 97, 97, 98, 98, 98])


def test_pool_without_holdout_and_empty() -> None:
    pool = SegmentPool(holdout_every=0)
    assert pool.recent_pairs()[0].shape == (0,)
    for i in range(30):
        pool.add(recorded(np.zeros((2, 3)), step=i))
    assert len(pool.snapshot()) == 30 and pool.held_out_snapshot() == []
    for kwargs in ({"capacity": 0}, {"holdout_every": -1}, {"holdout_capacity": 0}):
        with pytest.raises(ValueError):
            SegmentPool(**kwargs)


def test_pool_snapshots_are_copies_and_shares_hold_under_concurrent_adds() -> None:
    """The agent adds while the planner and the trainer read: a snapshot is a list of its own, and with
    several writers every segment is counted once and every 7th is held out. (Under CPython's GIL a
    deque copy is atomic, so an unlocked pool would rarely fail here; the counts and copies are what
    can break.)"""
    pool = SegmentPool(capacity=100_000, holdout_every=7, holdout_capacity=100_000)
    segments = [recorded(np.zeros((2, 3)), step=i) for i in range(5_000)]
    early = pool.snapshot()
    pool.add(segments[0])
    assert early == [] and len(pool.snapshot()) == 1  # not a view of the pool
    sizes: list[int] = []

    def add() -> None:
        for s in segments:
            pool.add(s)

    writers = [threading.Thread(target=add) for _ in range(4)]
    for writer in writers:
        writer.start()
    while any(writer.is_alive() for writer in writers):
        sizes.append(len(pool.snapshot()) + len(pool.held_out_snapshot()))
    for writer in writers:
        writer.join()
    assert sizes == sorted(sizes)  # a reader never sees the pool shrink
    assert pool.recorded == 20_001
    assert len(pool.held_out_snapshot()) == 20_001 // 7 and len(pool.snapshot()) == 20_001 - 20_001 // 7


# --- random rollouts -----------------------------------------------------------------------------


def test_random_rollout_starts_from_the_given_state() -> None:
    sim = make_simulator(TEST_ENV)
    sim.action_space.seed(2)
    sim.reset(seed=11)
    for _ in range(6):
        obs, *_ = sim.step(sim.action_space.sample())
    start = sim.snapshot()
    sim.close()
    rollout = random_rollout_from(TEST_ENV, seed=0)
    segment = rollout(start, 15)
    assert segment.start is start
    np.testing.assert_array_equal(segment.observations[0], obs)  # not the reset observation
    assert 1 <= len(segment) <= 15 and segment.actions.shape == (len(segment), 3)
    assert np.all(np.abs(segment.actions) <= 1.0)
    oracle = make_simulator(TEST_ENV)
    replay(oracle, segment, **TOLERANCE)  # its observations are those of the actions from that start
    again = rollout(start, 15)  # the same start again (its simulator was elsewhere): the same first observation
    np.testing.assert_array_equal(again.observations[0], obs)
    assert not np.array_equal(again.actions, segment.actions[: len(again)])  # fresh random actions


# --- the learned reward on the agent's steps -----------------------------------------------------


@pytest.fixture
def hopper_venvs() -> Iterator[tuple[DummyVecEnv, DummyVecEnv]]:
    """Two identical vectorised Hopper recorders (one to wrap, one to compare with)."""

    def make(seed: int) -> RecordingEnv:
        return RecordingEnv(TEST_ENV, segment_length=10, sink=lambda s: None, seed=seed)

    venvs = tuple(DummyVecEnv([lambda i=i: make(i) for i in range(2)]) for _ in range(2))  # type: ignore[misc]
    yield venvs  # type: ignore[misc]
    for venv in venvs:
        venv.close()


def test_learned_reward_scores_the_pair_the_agent_acted_on(hopper_venvs: tuple[DummyVecEnv, DummyVecEnv]) -> None:
    """r(s, a) = s[0] + 0.5 a[1]: each step's reward is that of the observation the action was taken
    at, also right after an auto-reset (the reset observation, not the terminal one)."""
    venv, twin = hopper_venvs
    weights = np.zeros((1, 11 + 3))
    weights[0, 0], weights[0, 11 + 1] = 1.0, 0.5
    env = LearnedRewardVecEnv(venv, exact_joint_reward(linear_snapshot({RATING: weights}, 11, 3)))
    obs = env.reset()
    np.testing.assert_array_equal(obs, twin.reset())
    actions_space = gym.spaces.Box(-1.0, 1.0, (2, 3), np.float32, seed=0)
    dones_seen = 0
    running, finished = np.zeros(2), []
    for _ in range(120):
        actions = actions_space.sample()
        next_obs, rewards, dones, infos = env.step(actions)
        running += rewards
        finished.extend(float(running[i]) for i in np.flatnonzero(dones))
        running[dones] = 0.0
        twin_obs, true_rewards, twin_dones, _ = twin.step(actions)
        assert isinstance(obs, np.ndarray) and isinstance(next_obs, np.ndarray)
        np.testing.assert_allclose(rewards, obs[:, 0] + 0.5 * actions[:, 1], rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(next_obs, twin_obs)
        np.testing.assert_array_equal(dones, twin_dones)
        assert [info["true_reward"] for info in infos] == true_rewards.tolist()
        for i in np.flatnonzero(dones):  # the next action is taken at the reset observation
            assert not np.array_equal(next_obs[i], infos[i]["terminal_observation"])
        dones_seen += int(dones.sum())
        obs = next_obs
    assert dones_seen >= 3, "no auto-reset happened: take more steps"
    assert env.reward_seconds > 0.0
    np.testing.assert_allclose(list(env.learned_returns), finished)  # each episode's learned return


def test_learned_reward_is_zero_before_any_model(hopper_venvs: tuple[DummyVecEnv, DummyVecEnv]) -> None:
    env = LearnedRewardVecEnv(hopper_venvs[0], JointReward())
    env.reset()
    _, rewards, _, infos = env.step(np.zeros((2, 3), dtype=np.float32))
    np.testing.assert_array_equal(rewards, [0.0, 0.0])
    assert all(info["true_reward"] != 0.0 for info in infos)  # Hopper's healthy reward is there to log
    assert env.scored_steps == env.clipped_steps == 0  # the zeros of no model are not the clip's


@pytest.mark.parametrize("clip", [True, False], ids=["clipped", "unclipped"])
def test_the_steps_the_survival_shifts_clip_pays_or_would_pay_nothing_are_counted(
    clip: bool, hopper_venvs: tuple[DummyVecEnv, DummyVecEnv]
) -> None:
    """r(s, a) = 3 a[1], shifted by 2: every action with a[1] < -2/3 is below the clip's 0 (clipped: paid 0;
    unclipped, the default: paid less than 0, and counted the same, so a run shows where a clip would bind)."""
    weights = np.zeros((1, 11 + 3))
    weights[0, 11 + 1] = 3.0
    joint_reward = JointReward(shift=2.0, clip=clip)
    joint_reward.publish_with_stats(linear_snapshot({RATING: weights}, 11, 3), np.zeros(1), np.ones(1), count=1e15)
    env = LearnedRewardVecEnv(hopper_venvs[0], joint_reward)
    env.reset()
    actions_space = gym.spaces.Box(-1.0, 1.0, (2, 3), np.float32, seed=1)
    below = 0
    for _ in range(60):
        actions = actions_space.sample()
        _, rewards, _, _ = env.step(actions)
        expected = 3 * actions[:, 1] + 2
        np.testing.assert_allclose(rewards, np.maximum(expected, 0) if clip else expected, rtol=1e-5, atol=1e-5)
        below += int(np.count_nonzero(expected < 0))
    assert env.scored_steps == 120 and env.clipped_steps == below and 5 < below < 40


# --- relabelling an off-policy agent's replay buffer -------------------------------------------------


class ActionLog(gym.Wrapper[np.ndarray, np.ndarray, np.ndarray, np.ndarray]):
    """Records each observation an action was taken at and the action exactly as the env received it."""

    def __init__(self, env: gym.Env[np.ndarray, np.ndarray]) -> None:
        super().__init__(env)
        self.observations: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []
        self._last: np.ndarray | None = None

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._last = obs
        return obs, info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, Any, bool, bool, dict[str, Any]]:
        assert self._last is not None
        self.observations.append(self._last)
        self.actions.append(np.array(action))
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._last = obs
        return obs, reward, terminated, truncated, info


def test_relabelled_rewards_score_the_actions_the_env_received() -> None:
    """SAC stores Box actions scaled to [-1, 1]; Pendulum's torques span [-2, 2], so a reward of the
    stored action would be half of the right one. The buffer wraps around (full) and is relabelled in
    several chunks."""
    logs: list[ActionLog] = []

    def make() -> ActionLog:
        logs.append(ActionLog(gym.make("Pendulum-v1")))
        return logs[-1]

    venv = DummyVecEnv([make, make])
    model = SAC("MlpPolicy", venv, buffer_size=50, learning_starts=10_000, seed=0, device="cpu")
    model.learn(total_timesteps=160)  # 80 steps per env, no gradient step
    buffer = model.replay_buffer
    assert buffer is not None and buffer.full and buffer.buffer_size == 25 and buffer.pos == 80 % 25
    # r(s, a) = s[2] + a[0] (angular velocity plus torque)
    snapshot = linear_snapshot({RATING: on_feature([1.0], 2, 4) + on_feature([1.0], 3, 4)}, 3, 1)
    true_rewards = buffer.rewards.copy()
    relabel_replay_buffer(buffer, exact_joint_reward(snapshot), model, chunk=7)
    assert not np.allclose(buffer.rewards, true_rewards)
    for row in range(buffer.buffer_size):
        step = max(s for s in range(80) if s % buffer.buffer_size == row)  # the latest step written there
        for e, log in enumerate(logs):
            np.testing.assert_allclose(buffer.observations[row, e], log.observations[step], rtol=1e-6)
            expected = log.observations[step][2] + log.actions[step][0]
            assert buffer.rewards[row, e] == pytest.approx(expected, abs=1e-4), (row, e)
    assert np.abs(buffer.actions).max() <= 1.0 < max(abs(a[0]) for log in logs for a in log.actions)
    # A buffer not yet full is relabelled up to where it has been written, and no further.
    buffer.full, buffer.pos = False, 5
    buffer.rewards[:] = -99.0
    relabel_replay_buffer(buffer, exact_joint_reward(snapshot), model)
    assert np.all(buffer.rewards[5:] == -99.0) and np.all(buffer.rewards[:5] != -99.0)
    venv.close()
