"""The oracle's simulator: exact snapshot/restore, replay checks, and lockstep rollouts."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from protocol import Backend, Segment, SimState
from simulation.registry import MUJOCO_ENV_IDS, UnknownEnvironment
from simulation.simulators import (
    MujocoSimulator,
    ReplayMismatch,
    RestoreError,
    make_simulator,
    replay,
    rollout_batch,
)
from tests.support import TEST_ENV
from tests.support.recordings import ORACLE_ATOL, ORACLE_RTOL, Recording, record, scramble, with_observations


@pytest.fixture(scope="module")
def hopper() -> Iterator[MujocoSimulator]:
    sim = make_simulator(TEST_ENV)
    yield sim
    sim.close()


@pytest.fixture(scope="module")
def hopper_recording() -> Recording:
    """Twenty random Hopper steps from a state five steps into an episode (recorded in its own simulator)."""
    sim = make_simulator(TEST_ENV)
    recording = record(sim, seed=4, warmup=5, length=20)
    sim.close()
    assert len(recording.segment) == 20 and not recording.ended
    return recording


# --- exact restore -----------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", MUJOCO_ENV_IDS)
def test_restore_replays_bit_exactly(env_id: str) -> None:
    """Restored in another simulator that was elsewhere, random actions from a mid-episode state give
    exactly (np.array_equal) the observations and rewards of the original run."""
    recorder, replayer = make_simulator(env_id), make_simulator(env_id)
    try:
        for seed in range(1, 11):
            recording = record(recorder, seed=seed, warmup=5, length=30)
            scramble(replayer, seed=100 + seed)
            first = replayer.restore(recording.segment.start)
            assert np.array_equal(first, recording.segment.observations[0]), f"seed {seed}: restored observation"
            observations, rewards = [first], []
            for action in recording.segment.actions:
                obs, reward, _, _ = replayer.step(action)
                observations.append(obs)
                rewards.append(reward)
            expected = [*recording.segment.observations, recording.next_observation]
            mismatched = [
                t for t, (a, b) in enumerate(zip(observations, expected, strict=True)) if not np.array_equal(a, b)
            ]
            assert not mismatched, f"seed {seed}: observations differ at steps {mismatched}"
            assert np.array_equal(np.asarray(rewards), recording.rewards), f"seed {seed}: rewards differ"
            # replay() with zero tolerance agrees.
            scramble(replayer, seed=200 + seed)
            assert np.array_equal(replay(replayer, recording.segment, rtol=0.0, atol=0.0), recording.rewards)
    finally:
        recorder.close()
        replayer.close()


@pytest.mark.parametrize("env_id", MUJOCO_ENV_IDS)
def test_replay_accepts_honest_segments_at_the_oracle_tolerance(env_id: str) -> None:
    """What the oracle relies on: an honestly recorded segment replays within its default tolerance
    and the rewards it computes are the env's."""
    recorder, replayer = make_simulator(env_id), make_simulator(env_id)
    try:
        for seed in range(1, 11):
            recording = record(recorder, seed=seed, warmup=5, length=30)
            scramble(replayer, seed=100 + seed)
            rewards = replay(replayer, recording.segment, rtol=ORACLE_RTOL, atol=ORACLE_ATOL)
            np.testing.assert_allclose(rewards, recording.rewards, rtol=1e-7, atol=1e-7)
    finally:
        recorder.close()
        replayer.close()


def test_snapshot_carries_the_time_limit_counter(hopper: MujocoSimulator, hopper_recording: Recording) -> None:
    start = hopper_recording.segment.start
    assert start.backend is Backend.MUJOCO and start.elapsed_steps == 5
    assert start.physics is not None and start.physics.shape == (hopper.state_size,)
    hopper.restore(start)
    hopper.step(hopper_recording.segment.actions[0])
    assert hopper.snapshot().elapsed_steps == 6


def test_make_simulator_refuses_an_env_without_exact_restore() -> None:
    with pytest.raises(UnknownEnvironment, match="unknown environment 'CartPole-v1'"):  # a ValueError
        make_simulator("CartPole-v1")


# --- replay checks ---------------------------------------------------------------------------


def test_replay_returns_the_rewards_of_an_honest_segment(hopper: MujocoSimulator, hopper_recording: Recording) -> None:
    rewards = replay(hopper, hopper_recording.segment, rtol=ORACLE_RTOL, atol=ORACLE_ATOL)
    assert rewards.shape == (20,) and rewards.dtype == np.float64
    np.testing.assert_allclose(rewards, hopper_recording.rewards, rtol=1e-9, atol=1e-9)


def test_replay_tolerates_noise_below_the_tolerance(hopper: MujocoSimulator, hopper_recording: Recording) -> None:
    observations = hopper_recording.segment.observations + 1e-9
    replay(hopper, with_observations(hopper_recording.segment, observations), rtol=ORACLE_RTOL, atol=ORACLE_ATOL)


@pytest.mark.parametrize("step", [0, 7, 19])
def test_replay_refuses_a_perturbed_observation(
    hopper: MujocoSimulator, hopper_recording: Recording, step: int
) -> None:
    observations = np.array(hopper_recording.segment.observations)
    observations[step, 3] += 1e-3
    with pytest.raises(ReplayMismatch, match=rf"observation {step} does not replay: feature 3"):
        replay(hopper, with_observations(hopper_recording.segment, observations), rtol=ORACLE_RTOL, atol=ORACLE_ATOL)


def _until_termination(seed: int) -> Recording:
    """Random Hopper steps from a reset until the episode terminates (it falls long before the limit)."""
    sim = make_simulator(TEST_ENV)
    recording = record(sim, seed=seed, warmup=0, length=500)
    sim.close()
    assert recording.ended and len(recording.segment) < 500, "random Hopper did not fall"
    return recording


def test_replay_accepts_a_segment_ending_at_termination(hopper: MujocoSimulator) -> None:
    recording = _until_termination(seed=0)
    rewards = replay(hopper, recording.segment, rtol=ORACLE_RTOL, atol=ORACLE_ATOL)
    assert len(rewards) == len(recording.segment)


def test_replay_refuses_a_segment_going_past_termination(hopper: MujocoSimulator) -> None:
    recording = _until_termination(seed=0)
    segment = recording.segment
    past = Segment(
        observations=np.concatenate([segment.observations, recording.next_observation[None]]),
        actions=np.concatenate([segment.actions, segment.actions[-1:]]),
        start=segment.start,
    )
    with pytest.raises(ReplayMismatch, match=rf"terminated after step {len(segment) - 1}"):
        replay(hopper, past, rtol=ORACLE_RTOL, atol=ORACLE_ATOL)


def test_replay_refuses_a_segment_going_past_the_time_limit(
    hopper: MujocoSimulator, hopper_recording: Recording
) -> None:
    limit = hopper.max_episode_steps
    assert limit == 1000
    segment = hopper_recording.segment
    assert segment.start.physics is not None
    late = SimState(Backend.MUJOCO, elapsed_steps=limit - 3, physics=segment.start.physics)
    # Three steps reach the limit on their last step: fine; five go past it.
    three = Segment(segment.observations[:3], segment.actions[:3], late)
    assert len(replay(hopper, three, rtol=ORACLE_RTOL, atol=ORACLE_ATOL)) == 3
    five = Segment(segment.observations[:5], segment.actions[:5], late)
    with pytest.raises(ReplayMismatch, match="truncated by the time limit after step 2"):
        replay(hopper, five, rtol=ORACLE_RTOL, atol=ORACLE_ATOL)


@pytest.mark.parametrize(
    "actions",
    [
        pytest.param(lambda a: np.concatenate([a, a[:, :1]], axis=1), id="one-dimension-too-many"),
        pytest.param(lambda a: a[:, :2], id="one-dimension-too-few"),
        pytest.param(lambda a: np.rint(a).astype(np.int64)[:, 0], id="discrete"),
    ],
)
def test_replay_refuses_actions_of_the_wrong_shape(
    hopper: MujocoSimulator, hopper_recording: Recording, actions: object
) -> None:
    segment = hopper_recording.segment
    wrong = Segment(segment.observations, actions(np.asarray(segment.actions)), segment.start)  # type: ignore[operator]
    with pytest.raises(ReplayMismatch, match="actions have dtype"):
        replay(hopper, wrong, rtol=ORACLE_RTOL, atol=ORACLE_ATOL)


def test_replay_refuses_observations_of_the_wrong_shape(hopper: MujocoSimulator, hopper_recording: Recording) -> None:
    segment = hopper_recording.segment
    wide = np.concatenate([segment.observations, segment.observations[:, :1]], axis=1)
    with pytest.raises(ReplayMismatch, match="observations have shape"):
        replay(hopper, with_observations(segment, wide), rtol=ORACLE_RTOL, atol=ORACLE_ATOL)


# --- restore errors --------------------------------------------------------------------------


def _physics(recording: Recording) -> np.ndarray:
    physics = recording.segment.start.physics
    assert physics is not None
    return np.asarray(physics)


@pytest.mark.parametrize("delta", [-1, 1])
def test_restore_refuses_physics_of_the_wrong_size(
    hopper: MujocoSimulator, hopper_recording: Recording, delta: int
) -> None:
    physics = _physics(hopper_recording)
    resized = np.resize(physics, physics.size + delta)
    with pytest.raises(RestoreError, match=f"has {physics.size + delta} values; {TEST_ENV} needs {physics.size}"):
        hopper.restore(SimState(Backend.MUJOCO, 5, physics=resized))


@pytest.mark.parametrize(
    "state",
    [
        SimState(Backend.HIGHWAY, 3, reset_seed=1, action_history=np.zeros(3, dtype=np.int64)),
        SimState(Backend.METAWORLD, 3, physics=np.zeros(58), prev_obs=np.zeros(18), path_length=3, task=np.zeros(6)),
    ],
    ids=["highway", "metaworld"],
)
def test_restore_refuses_another_backend(hopper: MujocoSimulator, state: SimState) -> None:
    with pytest.raises(RestoreError, match=f"not '{state.backend.value}'"):
        hopper.restore(state)


def test_restore_refuses_elapsed_steps_at_or_past_the_time_limit(
    hopper: MujocoSimulator, hopper_recording: Recording
) -> None:
    physics = _physics(hopper_recording)
    limit = hopper.max_episode_steps
    assert limit is not None
    hopper.restore(SimState(Backend.MUJOCO, limit - 1, physics=physics))  # the last step still fits
    for elapsed in (limit, limit + 10):
        with pytest.raises(RestoreError, match=f"elapsed_steps {elapsed} is at or past the time limit {limit}"):
            hopper.restore(SimState(Backend.MUJOCO, elapsed, physics=physics))


def test_replay_reports_restore_errors_as_restore_errors(hopper: MujocoSimulator, hopper_recording: Recording) -> None:
    segment = hopper_recording.segment
    bad = Segment(segment.observations, segment.actions, SimState(Backend.MUJOCO, 5, physics=np.zeros(3)))
    with pytest.raises(RestoreError):
        replay(hopper, bad, rtol=ORACLE_RTOL, atol=ORACLE_ATOL)


# --- rollouts --------------------------------------------------------------------------------


def test_rollout_batch_stops_each_rollout_when_its_episode_ends(hopper_recording: Recording) -> None:
    """Random behaviour falls (terminates) long before the horizon; a start three steps before the
    time limit is truncated after three steps; the other rollouts go on without it."""
    start = hopper_recording.segment.start
    late = SimState(Backend.MUJOCO, 997, physics=_physics(hopper_recording))
    sims = [make_simulator(TEST_ENV) for _ in range(3)]
    rng = np.random.default_rng(0)
    batch_sizes: list[int] = []

    def act(observations: np.ndarray) -> np.ndarray:
        batch_sizes.append(len(observations))
        return rng.uniform(-1, 1, size=(len(observations), 3)).astype(np.float32)

    horizon = 400
    rollouts = rollout_batch(sims, [start, late, start], horizon, act)
    lengths = [len(r.rewards) for r in rollouts]
    assert lengths[1] == 3
    assert 3 < lengths[0] < horizon and 3 < lengths[2] < horizon
    assert batch_sizes[0] == 3 and batch_sizes == sorted(batch_sizes, reverse=True)
    assert len(batch_sizes) == max(lengths)

    checker = sims[0]
    for rollout, length in zip(rollouts, lengths, strict=True):
        assert rollout.observations.shape == (length, 11) and rollout.actions.shape == (length, 3)
        obs = checker.restore(rollout.start)
        assert np.array_equal(obs, rollout.observations[0])
        ends = []
        for t, action in enumerate(rollout.actions):
            assert np.array_equal(obs, rollout.observations[t])
            obs, reward, terminated, truncated = checker.step(action)
            assert reward == rollout.rewards[t]
            ends.append(terminated or truncated)
        assert ends[-1] and not any(ends[:-1]), "a rollout must stop exactly when its episode ends"
    # A rollout is a segment the oracle's own replay accepts bit-exactly.
    assert np.array_equal(replay(checker, rollouts[0].to_segment(), rtol=0.0, atol=0.0), rollouts[0].rewards)
    for sim in sims:
        sim.close()
