"""What every fit of one diagnosis shares: the robot file, the recording, the samples the
fits use, their training split, the cables' sliding directions and the noise."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..params import RobotParams
from ..recording import Recording
from .noise import Noise


@dataclass(frozen=True)
class FitProblem:
    """One diagnosis' fitting problem.

    robot: the robot file p; recording: the measured data (outliers as `nan`); samples
    (m,): indices of the recorded samples the fits use, in order; train (m,): True for the
    samples whose residuals are fitted (the rest are held out); slide (N, ...): sliding
    directions of every recorded sample (`replay.slide_directions`); noise: the channels'
    noise levels the residuals are normalised by.
    """

    robot: RobotParams
    recording: Recording
    samples: np.ndarray
    train: np.ndarray
    slide: np.ndarray
    noise: Noise

    @property
    def held(self) -> np.ndarray:
        """(m,) True for the held-out samples."""
        return ~self.train

    def with_slide(self, slide: np.ndarray | None) -> FitProblem:
        """The same problem under other sliding directions (None: these)."""
        return self if slide is None else replace(self, slide=slide)
