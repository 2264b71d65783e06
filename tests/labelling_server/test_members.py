"""Members of clusters people see: the pairs nearest each centre, spread out, kept while they fit."""

from __future__ import annotations

import numpy as np
import pytest

from ground_truth.clusters import ClusterModel, Features
from labelling_server.members import ClusterMembers, Piece
from protocol import Backend, SimState

START = SimState(Backend.MUJOCO, elapsed_steps=0, physics=np.zeros(3))


def _features() -> Features:
    # standardised = raw: mean 0, std 1 in every feature (obs 2-d, action 1-d)
    grid = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    return Features(grid[:, :2], grid[:, 2:].astype(np.float32))


def _model(centers: list[list[float]], version: int = 0) -> ClusterModel:
    k = len(centers)
    return ClusterModel(np.array(centers), np.zeros((k, 2)), np.zeros((k, 1)), np.zeros(k), np.full(k, 10.0), version)


def _piece(xs: list[float], counted: int | None = None) -> Piece:
    """A piece whose pair t is at (x_t, 0, 0)."""
    observations = np.array([[x, 0.0] for x in xs])
    return Piece(START, observations, np.zeros((len(xs), 1), np.float32), counted or len(xs))


def test_members_are_the_pairs_nearest_the_centre_at_most_one_per_stretch() -> None:
    members = ClusterMembers(_features())
    assert members.nearest(_model([[0, 0, 0]]), 0, 2, spacing=3) == [], "nothing to show yet"
    a = _piece([5.0, 0.1, 0.2, 0.3, 4.0])
    b = _piece([0.25, 3.0, 3.0])
    members.add([a], keep=True)
    members.add([b])
    model = _model([[0.0, 0, 0], [7.0, 0, 0]])
    chosen = members.nearest(model, 0, 3, spacing=3)
    assert [(m.piece is a, m.step) for m in chosen] == [(True, 1), (False, 0)], (
        "a's steps 2 and 3 are within 3 steps of its step 1, b's 1 and 2 of its step 0"
    )
    assert chosen[0].distance == pytest.approx(0.01)
    assert [m.step for m in members.nearest(model, 1, 2, spacing=1)] == [0, 4], "(5, 0), then (4, 0)"
    beside_a = members.nearest(model, 0, 3, spacing=3, besides=_piece([5.0, 0.1, 0.2, 0.3, 4.0]).key)
    assert [(m.piece is b, m.step) for m in beside_a] == [(True, 0)], "a is the segment shown: not its own member"
    assert members.pairs == 8


def test_a_member_stays_while_it_is_still_near_the_moved_centre() -> None:
    members = ClusterMembers(_features())
    piece = _piece([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0])
    members.add([piece], keep=True)
    assert [m.step for m in members.nearest(_model([[0.0, 0, 0]]), 0, 1, spacing=1)] == [0]
    moved = _model([[1.0, 0, 0]], version=1)  # step 1 is nearest now, step 0 still among the 5 nearest
    assert [m.step for m in members.nearest(moved, 0, 1, spacing=1)] == [0], "its clip is rendered already"
    far = _model([[9.0, 0, 0]], version=2)
    assert [m.step for m in members.nearest(far, 0, 1, spacing=1)] == [9], "too far now: the nearest"


def test_the_oldest_pieces_asked_about_go_first_and_a_members_clip_surrounds_it() -> None:
    members = ClusterMembers(_features(), seen_steps=6)
    old, new = _piece([0.0, 0.0, 0.0, 0.0]), _piece([2.0, 2.0, 2.0, 2.0])
    members.add([old])
    members.add([new])
    assert members.pairs == 4, "the old piece made way"
    (member,) = members.nearest(_model([[0.0, 0, 0]]), 0, 1, spacing=1)
    assert member.piece is new
    long = _piece([float(x) for x in range(20)], counted=10)
    members.add([long], keep=True)
    (member,) = members.nearest(_model([[9.0, 0, 0]]), 0, 1, spacing=1)
    assert member.step == 9, "pairs past `counted` are context only"
    start, actions, skip, mark = member.clip_spec(3, 4)
    assert (start, len(actions), skip, mark) == (START, 13, 6, 3), "frames 6-13 (states 6-13), the member's at 3"
    with pytest.raises(ValueError, match="one action per observation"):
        Piece(START, np.zeros((3, 2)), np.zeros((2, 1)), 2)
