"""What every simulated run must hold, checked as it goes and at its end; each violation is one line.

- **budget**: the learner's received env steps never exceed the budget, and end exactly at it;
- **no duplicate**: no (actor, seq) is ingested twice by one learner;
- **credit**: no actor's received steps exceed the most the learner ever granted it (or held for it at a resume);
- **pace** (SAC): received steps stay within the update-to-data limit: warm-up + updates / utd, plus per id ever
  seen two credit windows (a lapsed grant may be reinstated) and one first grant;
- **liveness**: while one honest actor lives the run finishes within `SimSpec.liveness_bound_s`;
- **share**: beside an attacking identity of K streams, the honest streams keep at least (budget - K) / 2
  (docs/security.md);
- **reproduce**: the trace and the transitions the network carried (what a recorder keeps) rebuild the final
  weights bit for bit with `spf reproduce`'s code (`offline.reproduce.replay`), for a learner that never restarted;
  where a router restart lost trace messages, reproduce must refuse naming them (never a false DIFFERENT).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from services.protocol import codec, errors, keys, messages

from .spec import SimResult

if TYPE_CHECKING:
    from .processes import LearnerProcess, SimWorld


class Watch:
    """Taps the network (as a recorder would) and checks the learner after each of its steps."""

    def __init__(self, world: "SimWorld"):
        self.world = world
        self.violations: list[str] = []
        self.granted: dict[str, int] = {}
        self.ingested: set[tuple[str, int]] = set()
        self.payloads: dict[tuple[str, int], list[bytes]] = {}
        self.traces: list[messages.Trace] = []
        self.ids_seen: set[str] = set()

    def fail(self, what: str) -> None:
        if what not in self.violations:
            self.violations.append(what)
            self.world.sched.note(f"VIOLATION {what}")

    def new_learner(self, learner: "LearnerProcess") -> None:
        self.granted = dict(learner.restored)
        self.ingested = set()
        self.traces = []

    def on_put(self, key: str, payload: bytes) -> None:
        try:
            _, stream, actor = keys.parse_key(key)
        except errors.WireError:
            return
        run = self.world.run
        if stream == "credits":
            msg = codec.decode(payload, messages.Credits, run)
            self.granted[msg.actor] = max(self.granted.get(msg.actor, 0), msg.granted)
            self.world.sched.note(f"credits -> {msg.actor}: granted {msg.granted}, received {msg.received_steps} "
                                  f"up to seq {msg.received_seq}")
        elif stream == "transitions":
            msg = codec.decode(payload, messages.TransitionBatch, run)
            self.world.sched.note(f"batch <- {actor}: seq {msg.header.seq}, {msg.n} steps")
            if msg.header.sender == actor:
                self.payloads.setdefault((actor, msg.header.seq), []).append(payload)
        elif stream == "trace":
            self.on_trace(codec.decode(payload, messages.Trace, run))

    def on_trace(self, trace: messages.Trace) -> None:
        self.traces.append(trace)
        for op in trace.ops:
            if op[0] == "ingest":
                batch = (op[1], op[2])
                if batch in self.ingested:
                    self.fail(f"duplicate: batch {batch} ingested twice")
                self.ingested.add(batch)

    def after_step(self, process: "LearnerProcess") -> None:
        learner, spec = process.learner, self.world.spec
        ledger = learner.ledger
        if ledger.env_steps > spec.budget:
            self.fail(f"budget: {ledger.env_steps} env steps received on a budget of {spec.budget}")
        if ledger.env_steps != learner.trainer.env_steps:  # one count: what the ledger took is what was trained on
            self.fail(f"count: the ledger received {ledger.env_steps} env steps, the trainer stored "
                      f"{learner.trainer.env_steps}")
        for actor, book in ledger.actors.items():
            self.ids_seen.add(actor)
            if book.received > self.granted.get(actor, 0):
                self.fail(f"credit: actor {actor} has {book.received} steps received, granted at most "
                          f"{self.granted.get(actor, 0)}")
        if not learner.schedule.on_policy and learner.schedule.pretrained:
            ids = len(self.ids_seen)
            limit = (learner.schedule.warmup + int(learner.agent.rl_updates) / learner.schedule.utd
                     + ids * (2 * spec.credit_window + spec.first_grant))
            if ledger.env_steps > limit:
                self.fail(f"pace: {ledger.env_steps} env steps received after {int(learner.agent.rl_updates)} "
                          f"updates (limit {limit:.0f})")

    def books(self) -> str:
        learner = self.world.learner.learner
        rows = [f"{a}: granted {b.granted} received {b.received} next_seq {b.next_seq} lapsed {b.lapsed_grant} "
                f"alive {b.alive}" for a, b in sorted(learner.ledger.actors.items())]
        return "; ".join(rows) + f"; retired {sorted(learner.ledger.actors.retired)}"

    def result(self, cap: float) -> SimResult:
        world, spec = self.world, self.world.spec
        learner = world.learner.learner
        steps = learner.ledger.env_steps
        if not world.done:
            self.fail(f"liveness: not finished after {cap:.0f} virtual s at {steps} of {spec.budget} env steps "
                      f"({self.books()})")
        elif steps != spec.budget:
            self.fail(f"budget: finished at {steps} env steps on a budget of {spec.budget}")
        honest = sum(r for a, (r, _) in learner.ledger.actors.positions().items() if not a.startswith("evil-"))
        if spec.attacked and world.done and honest < (spec.budget - spec.actors) / 2:
            self.fail(f"share: the honest streams kept {honest} of {spec.budget} steps beside the attacker "
                      f"(at least {(spec.budget - spec.actors) / 2:.0f} promised)")
        if spec.reproduce and world.done and world.lives == 1:
            self.check_reproduces(learner)
        return SimResult(spec, steps, world.sched.t, world.done, self.violations, world.sched.log, honest)

    def check_reproduces(self, learner) -> None:
        """Identical final weights, or (only where a router restart lost some of them) the refusal `spf reproduce`
        gives a recording that lacks trace messages: a put while the router is down reaches nobody."""
        from services.offline.reproduce import ReproduceError, complete_traces, replay

        try:
            traces = complete_traces(self.traces, "the simulated run", self.world.run)
        except ReproduceError as error:
            if not any(f.kind == "router_restart" for f in self.world.spec.faults):
                self.fail(f"reproduce: {error}")
            return
        try:
            result = replay(learner.rc, self.world.run, self.payloads, traces, source="the simulated run")
        except ReproduceError as error:
            self.fail(f"reproduce: {error}")
            return
        if not result.identical:
            self.fail(f"reproduce: final state {result.final_hash[:12]} against the learner's "
                      f"{(result.recorded_hash or 'none')[:12]}")
