"""Transcriptions of multi-phase optimal control problems into NLPs."""

from ._base import AbstractTranscription as AbstractTranscription
from ._base import Layout as Layout
from ._base import PhaseTrajectory as PhaseTrajectory
from ._base import Trajectory as Trajectory
from ._base import TranscribedProblem as TranscribedProblem
from ._base import transcribe as transcribe
from ._hermite_simpson import HermiteSimpson as HermiteSimpson
from ._multiple_shooting import MultipleShooting as MultipleShooting
