"""The whole system under deterministic simulation (services/sim): the real learner and actors in one process on a
seeded network and clock. A fixed set of seeds holds every invariant; a seed replays its events exactly; and the
simulator finds the credit bugs it was built for when they are put back (bench/sim_bugs.py counts the seeds)."""
from __future__ import annotations

import logging

import pytest

from typer.testing import CliRunner

from services.cli import app
from services.learner.credits import ActorBook, CreditLedger
from services.sim.faults import Fault
from services.sim.network import Delays, key_matches
from services.sim.runner import describe, run_seeds
from services.sim.world import SimSpec, simulate

# Seeds 0-9, and the first seed that found each credit bug put back (bench/sim_bugs.py: overshoot 24, cycling 206,
# lapse_forever 225, blink_deadlock 286), so the set fails if any of those rules goes; about 15 s on one core.
# (Seeds 10-19 left the suite on 2026-12-25 for its time; `spf simulate --seeds N` runs any number more.)
FIXED_SEEDS = [*range(0, 10), 24, 206, 225, 286, 2110]  # 2110: a router restart loses trace messages


@pytest.fixture(autouse=True)
def quiet():
    logging.disable(logging.WARNING)
    yield
    logging.disable(logging.NOTSET)


@pytest.mark.slow
def test_a_fixed_set_of_seeds_holds_every_invariant():
    report = run_seeds(FIXED_SEEDS)
    assert report.seeds == len(FIXED_SEEDS)
    assert not report.failures, "\n".join(describe(r) for r in report.failures)


@pytest.mark.quick
@pytest.mark.parametrize("expr, key, matches", [
    ("spf/r/**", "spf/r/transitions/0", True), ("spf/r/**", "spf/other/transitions/0", False),
    ("spf/r/alive/actor/*", "spf/r/alive/actor/0", True), ("spf/r/alive/actor/*", "spf/r/alive/learner/learner", False),
    ("spf/r/alive/**", "spf/r/alive", True), ("spf/r/weights", "spf/r/weights/x", False)])
def test_the_simulated_network_matches_keys_as_zenoh_does(expr, key, matches):
    assert key_matches(expr, key) is matches


def test_a_seed_replays_the_same_event_sequence():
    first, again = simulate(3, reproduce=False), simulate(3, reproduce=False)
    assert first.log == again.log and len(first.log) > 100


@pytest.mark.parametrize("algo", ["sac", "ppo", "td3"])
def test_each_familys_run_reaches_its_exact_budget_and_its_recording_reproduces(algo, tmp_path):
    """Three real actors, the real learner and the real recorder on the simulated network; the MCAP file it wrote
    is read back by `spf inspect` and reproduced bit for bit by `spf reproduce` (both in-process here)."""
    from services.offline.reproduce import reproduce
    from services.recording.reader import inspect_mcap

    spec = SimSpec(seed=5, algo=algo, budget=600, actors=3, record=True)
    result = simulate(5, spec=spec, folder=tmp_path)
    assert result.ok and result.finished and result.env_steps == 600, describe(result)
    listing = CliRunner().invoke(app, ["inspect", str(result.recording)])
    assert listing.exit_code == 0 and "spf/sim5/trace" in listing.output, listing.output
    inspection = inspect_mcap(result.recording)
    batches = [c for c in inspection.channels if "/transitions/" in c.topic and c.message_encoding == "msgpack"]
    assert inspection.complete and {c.topic.rsplit("/", 1)[1] for c in batches} == {"0", "1", "2"}
    assert reproduce(result.recording).identical


def test_the_simulator_finds_the_budget_overshoot_of_an_actor_that_leaves(monkeypatch):
    spec = SimSpec.draw(24, reproduce=False)  # the first seed that found it (bench/sim_bugs.py overshoot)
    assert simulate(24, spec=spec).ok
    # The rule before: the budget summed the live books only, so a retired id's received steps were granted again.
    monkeypatch.setattr(CreditLedger, "committed", property(lambda self: sum(b.granted for b in self.actors.values())))
    broken = simulate(24, spec=spec)
    assert any(v.startswith("budget") for v in broken.violations), describe(broken)


def test_the_simulator_finds_fast_id_cycling_taking_the_honest_share(monkeypatch):
    spec = SimSpec(seed=1, budget=2000, actors=1, first_grant=64, update_cost_s=0.05, delays=Delays(p_slow=0.0),
                   faults=[Fault("attack", 0.3, attack="fast_cycle")], reproduce=False)
    held = simulate(1, spec=spec)
    assert held.ok and held.honest_steps >= 1000, describe(held)
    # The rule before: a token back after a blink was a new id, with a first grant out of the budget per cycle.
    monkeypatch.setattr(ActorBook, "is_new", property(lambda self: self.granted_at is None))
    broken = simulate(1, spec=spec)
    assert any(v.startswith("share") for v in broken.violations), describe(broken)


@pytest.mark.quick
def test_only_the_zenoh_transport_and_its_last_direct_users_import_zenoh():
    """The roles, the ports and the simulator reach the network through `services.protocol.transport` only."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    sources = [p for folder in ("services", "spf_core") for p in (root / folder).rglob("*.py")]
    importers = {p.relative_to(root).as_posix() for p in sources
                 if any(line.strip().startswith(("import zenoh", "from zenoh")) for line in p.read_text().splitlines())}
    # offline/replay.py still takes a session (not yet on the port: docs/testing.md).
    assert importers == {"services/protocol/bus.py", "services/offline/replay.py"}


def test_a_stalled_learner_says_so_with_its_books(monkeypatch, caplog):
    """With one old rule put back (a lapsed id whose late batch never comes stays lapsed: bench/sim_bugs.py
    lapse_forever found seed 225), the run stalls; the learner's log says so with every id's books, and its
    metrics carry the seconds it has been stalled."""
    original = CreditLedger.expire_leases

    def expire_leases_without_revival(self, now):
        for book in self.actors.values():
            if book.lapsed_at is not None:
                book.lapsed_at = now
        return original(self, now)

    monkeypatch.setattr(CreditLedger, "expire_leases", expire_leases_without_revival)
    logging.disable(logging.NOTSET)
    with caplog.at_level(logging.WARNING, logger="spf.learner"):
        result = simulate(225, reproduce=False)
    assert any(v.startswith("liveness") for v in result.violations), describe(result)
    stalls = [r.getMessage() for r in caplog.records if "stalled" in r.getMessage()]
    assert stalls and "granted" in stalls[0] and "lapsed" in stalls[0] and "alive True" in stalls[0], stalls[:1]
    assert len(stalls) >= 2  # repeated while the stall lasts
