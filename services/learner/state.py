"""What the learner's free functions (checkpoint positions and resume, the metrics message) read and set of it.

`role.Learner` has these attributes; the functions of `checkpoints.py` and `metrics.py` are typed against this
protocol, not the class, so they import nothing of the role (no circle between the role and its modules).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

from spf_core.agent import Agent
from spf_core.buffers import ReplayBuffer
from spf_core.schedule import TrainingSchedule
from spf_core.trainer import Trainer
from services.settings import ServiceConfig

from .credits import CreditLedger
from .evaluator import Evaluator
from .future_fit import FutureFitWatch
from .intake import Intake
from .kept import BestCheckpoint
from .ports import LearnerPorts


class LearnerState(Protocol):
    cfg: ServiceConfig
    trainer: Trainer
    agent: Agent
    buffer: ReplayBuffer
    schedule: TrainingSchedule
    ledger: CreditLedger
    intake: Intake
    evaluator: Evaluator
    future_fit: FutureFitWatch
    best: BestCheckpoint
    ports: LearnerPorts
    marks: Any  # role.LoopMarks
    ckpt_path: Path
    version: int
    restores: int
    unpublishable: int
    last_update_rate: float

    @property
    def env_steps(self) -> int: ...
