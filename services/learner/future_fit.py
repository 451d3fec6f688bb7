"""How well SPF's predictor matches the real future: its prediction against the empirical discounted
DTFT of the last completed episodes the learner received, as ``future_*`` metrics (read-only: it never
changes the agent)."""
from __future__ import annotations

import logging
import math

from spf_core.auxiliary import aux_task
from spf_core.config import RunConfig
from spf_core.prediction_quality import FUTURE_TAIL, RecentEpisodes, horizon_for, predictor_fit

log = logging.getLogger("spf.learner")


class FutureFitWatch:
    def __init__(self, rc: RunConfig, keep: int = 4):
        self.rc = rc
        self.recent = RecentEpisodes(keep=keep)
        self.values: dict[str, float] = {}  # the latest metrics, or why they are missing

    def add(self, sender: str, batch) -> None:
        """Follow an accepted batch's episodes (only SPF has a predictor to compare)."""
        if aux_task(self.rc.aux.kind).state_dtft:
            self.recent.add(sender, batch.obs, batch.act, batch.next_obs, batch.terminated, batch.truncated,
                            batch.episode)

    def measure(self, agent) -> None:
        if not aux_task(self.rc.aux.kind).state_dtft or not self.recent.completed:
            return
        rc = self.rc
        fit = predictor_fit(agent.aux, self.recent.completed, rc.aux.edge_rows,
                            normalize=agent.obs_norm if agent.normalises_obs(rc) else None)
        if fit is not None:
            self.values = fit.metrics()
        elif not self.values or "future_needs_steps" in self.values:
            self.values = self.unavailable()

    def unavailable(self) -> dict[str, float]:
        """Why the metrics are missing, once in the log and on the metrics stream (spf up's table)."""
        needs = horizon_for(self.rc.aux.gamma, FUTURE_TAIL)
        longest = max(len(ep.next_obs) for ep in self.recent.completed)
        fits = gamma_that_fits(longest)
        if not self.values:
            log.info("learner: spf vs future not measured: no episode long enough (a state needs %d steps after it "
                     "at gamma %g for 95%% of its discounted future; the longest episode so far has %d, and only "
                     "terminated episodes count whole); it is measurable with episodes of %d steps or more (a longer "
                     "time limit), or with aux.gamma %g or lower (--set aux.gamma=%g, which changes what SPF "
                     "predicts)", needs, self.rc.aux.gamma, longest, needs, fits, fits)
        return {"future_needs_steps": float(needs), "future_longest_episode": float(longest),
                "future_fits_gamma": fits}


def gamma_that_fits(steps: int) -> float:
    """The largest gamma (to 3 decimals) whose discounted future is 95% inside ``steps`` steps."""
    gamma = math.floor(FUTURE_TAIL ** (1.0 / max(steps, 1)) * 1000) / 1000
    return gamma if horizon_for(gamma, FUTURE_TAIL) <= steps else gamma - 0.001
