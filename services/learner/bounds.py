"""The value bounds a transition batch must keep before it may enter the replay buffer.

The wire format already refuses NaN and Inf; these refuse the finite values that would still
overflow an update (a reward of 3e38 makes the next critic loss Inf and the weights NaN). The
limits are far outside what a MuJoCo task produces, so an honest actor never meets them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.protocol import errors, messages

# Actions: SAC's are tanh-squashed into [-1, 1] and the learner clips before storing; PPO stores the raw
# Gaussian sample for its log-prob, a few standard deviations around a mean in [-1, 1].
ACTION_BOUND = 100.0
# log pi(a|s) of a diagonal Gaussian over at most a few dozen action dims stays within a few hundred.
LOGP_BOUND = 1e4


@dataclass(frozen=True)
class ValueBounds:
    obs: float
    reward: float

    def check(self, msg: messages.TransitionBatch) -> None:
        """Raise WireError(``out_of_range``) naming the first field beyond its bound."""
        for name, bound in (("obs", self.obs), ("next_obs", self.obs), ("rew", self.reward),
                            ("act", ACTION_BOUND), ("logp", LOGP_BOUND)):
            values = getattr(msg, name)
            if values is not None and values.size and np.abs(values).max() > bound:
                raise errors.WireError("out_of_range", f"{name} reaches {float(np.abs(values).max()):.3g}, "
                                                     f"beyond the bound {bound:g}")
