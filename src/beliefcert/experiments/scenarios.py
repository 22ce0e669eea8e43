"""Special starts for the paper's illustrative figures.

`BumperRightBump` is the start of Fig. ConflictRes (Section "Using the BCLF to resolve
conflict"): "the robot starts from an initial uniform belief and bumps into the right wall.  As
a result, the belief becomes multimodal".  We build that belief directly instead of simulating
the drive: every particle of Bumper's uniform initial belief (and the true state, drawn from the
same distribution) is moved east until it meets the wall in front of it.  On our map that wall
is the right wall x = ``width`` above the notch (y >= ``notch_y``) and the notch's left face
x = ``notch_x`` below it, so the belief is bimodal: one mode on the right wall below the goal
disc, one on the notch face below the avoid disc.  This is the belief a noiseless drive east
at full speed ends with when the bump is measured (with the process noise, the drive's
diffusion of 0.04 sqrt(t) per axis is small against the 2 x 1.6 m box).  Everything else is
Bumper's, including the shipped BCLF (``bclf_model = "bumper"``): the network was trained on
beliefs from the uniform start and is used here on beliefs it reaches after a right-wall bump.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..problem import identity
from ..problems.bumper import Bumper


@dataclass(frozen=True, eq=False)
class BumperRightBump(Bumper):
    """Constrained Bumper right after a bump on the right wall (Fig. ConflictRes)."""

    name: str = identity("bumper-right-bump")

    #: the BCLF is Bumper's (same dynamics, sensor, eps and action set)
    bclf_model = "bumper"

    def bump_right(self, X: np.ndarray) -> np.ndarray:
        """Each position moved east to the wall in front of it (the notch face below
        ``notch_y``, the right wall above)."""
        X = np.array(X, dtype=float, copy=True)
        X[:, 0] = np.where(X[:, 1] < self.notch_y, self.notch_x, self.width)
        return X

    def sample_initial(self, N, rng):
        return self.bump_right(super().sample_initial(N, rng))

    def initial_state(self, rng):
        return self.sample_initial(1, rng)[0]
