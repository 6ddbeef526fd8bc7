"""bench/bench_reregister.py: each round starts from the pose before it, rounds are computed once, the best wins."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from m23d.bench.bench_reregister import _Rounds


@dataclass
class _Reg:
    T_cam_from_cloud: np.ndarray
    success: bool
    pose_found: bool
    num_inliers: int


class _Fake:
    """Round k's pose is a translation by k along x; its inliers follow ``inliers``; no pose after ``found``."""

    info = None

    def __init__(self, inliers, found=99):
        self.inliers, self.found, self.calls = inliers, found, []

    def register(self, image, cloud, K, T_init=None):
        k = len([c for c in self.calls if c[0] is image])
        self.calls.append((image, None if T_init is None else T_init.copy()))
        T = np.eye(4)
        T[0, 3] = k + 1
        return _Reg(T, success=self.inliers[k] > 50, pose_found=k < self.found, num_inliers=self.inliers[k])


def test_each_round_starts_from_the_last_pose_and_is_computed_once():
    fake = _Fake([30, 80, 60])
    rounds = _Rounds(fake, 3)
    image, cloud = np.zeros((2, 2, 3), np.uint8), np.zeros((5, 3))
    answers = []
    for pick in (0, 1, 2, None):
        rounds.pick = pick
        answers.append(rounds.register(image, cloud, np.eye(3)).T_cam_from_cloud[0, 3])
    assert answers == [1, 2, 3, 2]  # the best is the accepted round with the most inliers
    assert len(fake.calls) == 3  # every pick reads the same three registrations
    assert fake.calls[0][1] is None and fake.calls[1][1][0, 3] == 1 and fake.calls[2][1][0, 3] == 2


def test_rounds_stop_when_no_pose_is_found():
    fake = _Fake([30, 20, 10], found=1)
    rounds = _Rounds(fake, 3)
    image, cloud = np.zeros((2, 2, 3), np.uint8), np.zeros((5, 3))
    rounds.pick = 2
    reg = rounds.register(image, cloud, np.eye(3))
    assert len(fake.calls) == 2 and not reg.pose_found  # round 2 found nothing: there is no round 3, it stands
