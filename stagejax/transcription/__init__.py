"""Transcriptions of multi-phase optimal control problems into NLPs."""

from ._base import AbstractTranscription as AbstractTranscription
from ._grid import Layout as Layout
from ._hermite_simpson import HermiteSimpson as HermiteSimpson
from ._multiple_shooting import MultipleShooting as MultipleShooting
from ._transcribed import PhaseTrajectory as PhaseTrajectory
from ._transcribed import Trajectory as Trajectory
from ._transcribed import TranscribedProblem as TranscribedProblem
from ._transcribed import transcribe as transcribe
