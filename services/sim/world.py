"""One simulated run: the real learner, K real actors (and maybe an attacker) on one seeded network.

`simulate(seed)` draws everything from the seed (the run's size, the network's delays, the faults), runs the
processes on the virtual clock until the learner finishes or the virtual-time cap passes, and returns the
`SimResult` with every invariant violation (`invariants.py`) and the event log to print for a failing seed.
The same seed gives the same event sequence (one `random.Random`, no real time, no threads but the learner's
final evaluation, which it joins).
"""
from __future__ import annotations

import tempfile
from pathlib import Path

from spf_core.envs import env_dims
from services.recording.writer import Recorder
from services.settings import ServiceConfig

from . import invariants
from .faults import Fault
from .network import Scheduler, SimNetwork
from .processes import ActorProcess, Attacker, LearnerProcess
from .spec import ENV, LEASE_S, SimResult, SimSpec


class SimWorld:
    def __init__(self, spec: SimSpec, folder: Path):
        self.spec, self.folder, self.run = spec, folder, f"sim{spec.seed}"
        self.sched = Scheduler(spec.seed)
        self.net = SimNetwork(self.sched, spec.delays)
        self.obs_dim, self.act_dim = env_dims(ENV)
        self.actors: dict[str, ActorProcess] = {}
        self.incarnations: dict[str, int] = {}
        self.learner: LearnerProcess | None = None
        self.lives = 0
        self.attacker: Attacker | None = None
        self.attacker_sent = 0
        self.slow_updates: list[float] = []
        self.done = False
        self.watch = invariants.Watch(self)
        self.net.taps.append(self.watch.on_put)
        self.recorder: Recorder | None = None

    def service_config(self, resume: bool = False, actor_id: str = "") -> ServiceConfig:
        s = self.spec
        overrides = {"train": {"warmup_steps": min(100, s.budget // 4), "pretrain_updates": 0, "eval_interval": 10**9,
                               "eval_episodes": 1, "replay_size": 4096, "torch_threads": 1},
                     "sac": {"hidden": [16], "batch_size": 16, "utd": 0.25},
                     "td3": {"hidden": [16], "batch_size": 16, "utd": 0.25},
                     "ppo": {"hidden": [16], "rollout_steps": 200, "epochs": 1, "minibatch": 64}}
        return ServiceConfig(
            run_id=self.run, agent={"env": ENV, "algo": s.algo, "aux": "raw", "steps": s.budget, "seed": s.seed,
                                    "device": "cpu", "overrides": overrides},
            learner={"checkpoint_dir": str(self.folder), "resume": resume, "checkpoint_every": 20,
                     "credit_window": s.credit_window, "first_grant": s.first_grant, "lease_s": LEASE_S,
                     "weights_every": 10},
            actor={"id": actor_id or "0", "batch": s.batch})

    # the run
    def start(self) -> None:
        if self.spec.record:  # first, as `spf up` starts it: it must see the learner's first trace
            self.recorder = Recorder(self.net.transport("recorder"), self.run, self.folder / f"{self.run}.mcap",
                                     self.service_config().recorded())
        self.start_learner(resume=False)
        for k in range(self.spec.actors):
            self.start_actor(str(k))
        for fault in self.spec.faults:
            self.sched.at(fault.at, lambda f=fault: self.apply(f))

    def start_learner(self, resume: bool) -> None:
        self.lives += 1
        self.sched.note(f"learner starts (life {self.lives}, resume={resume})")
        self.learner = LearnerProcess(self, resume, self.lives)
        self.watch.new_learner(self.learner)

    def start_actor(self, actor_id: str) -> None:
        self.incarnations[actor_id] = self.incarnations.get(actor_id, 0) + 1
        self.sched.note(f"actor {actor_id} starts (incarnation {self.incarnations[actor_id]})")
        self.actors[actor_id] = ActorProcess(self, actor_id, self.incarnations[actor_id])

    def learner_finished(self, learner: LearnerProcess) -> None:
        self.done = True
        self.sched.note(f"learner finished at {learner.learner.env_steps} env steps")

    def take_slow_update(self) -> float:
        return self.slow_updates.pop() if self.slow_updates else 0.0

    def check_learner(self, learner: LearnerProcess) -> None:
        self.watch.after_step(learner)

    # faults
    def apply(self, fault: Fault) -> None:
        if self.done:
            return
        self.sched.note(f"fault {fault}")
        actor = self.actors.get(str(fault.target))
        handler = getattr(self, f"fault_{fault.kind}")
        handler(fault, actor)

    def fault_blink(self, fault: Fault, actor: ActorProcess | None) -> None:
        if actor is not None and actor.node.up:
            self.net.disconnect(actor.node)
            self.sched.after(fault.duration, lambda: self.net.reconnect(actor.node))

    def fault_starve(self, fault: Fault, actor: ActorProcess | None) -> None:
        if actor is not None and actor.node.up:
            actor.pause(fault.duration)

    def fault_kill_restart(self, fault: Fault, actor: ActorProcess | None) -> None:
        if actor is not None and actor.node.up:
            actor.kill()
            self.sched.after(fault.duration, lambda: None if self.done else self.start_actor(str(fault.target)))

    def fault_leave(self, fault: Fault, actor: ActorProcess | None) -> None:
        if actor is not None and actor.node.up:
            actor.actor.on_stop_signal()
            actor.wake()

    def fault_learner_restart(self, fault: Fault, actor: ActorProcess | None) -> None:
        if self.learner is not None and self.learner.node.up and not self.learner.finished:
            self.learner.kill()
            self.sched.after(fault.duration, lambda: None if self.done else self.start_learner(resume=True))

    def fault_router_restart(self, fault: Fault, actor: ActorProcess | None) -> None:
        self.net.restart_router(fault.duration)

    def fault_clock_jump(self, fault: Fault, actor: ActorProcess | None) -> None:
        """One process's monotonic clock jumps forward (a VM resumed): an odd target's actor, else the learner."""
        process = actor if actor is not None and fault.target % 2 else self.learner
        if process is not None:
            process.clock_offset += fault.duration

    def fault_slow_update(self, fault: Fault, actor: ActorProcess | None) -> None:
        self.slow_updates.append(fault.duration)

    def fault_attack(self, fault: Fault, actor: ActorProcess | None) -> None:
        streams = [f"evil-{k}" for k in range(max(1, self.spec.actors))]
        self.attacker = Attacker(self, fault.attack, streams, self.obs_dim, self.act_dim)

    # the result
    def run_to_end(self) -> SimResult:
        self.start()
        cap = self.spec.liveness_bound_s()
        while not self.done and self.sched.t <= cap and self.sched.run_one():
            pass
        if self.done:  # let the actors hear the stop and leave
            end = self.sched.t + 5.0
            while self.sched.t <= end and self.sched.run_one():
                pass
        result = self.watch.result(cap)
        if self.recorder is not None:
            self.recorder.close()
            result.recording = self.recorder.path
        return result


def simulate(seed: int, attacks: bool = True, reproduce: bool = True, spec: SimSpec | None = None,
             folder: Path | None = None) -> SimResult:
    """Run one seed (or ``spec``) to its end and check every invariant; files (checkpoints, a recording) go to
    ``folder`` if given, else to a temporary one."""
    spec = spec or SimSpec.draw(seed, attacks=attacks, reproduce=reproduce)
    if folder is not None:
        return SimWorld(spec, Path(folder)).run_to_end()
    with tempfile.TemporaryDirectory(prefix="spf-sim-") as tmp:
        return SimWorld(spec, Path(tmp)).run_to_end()
