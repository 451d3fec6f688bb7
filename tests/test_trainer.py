"""The one trainer's pieces: the trace's codec, and the evaluation grid `spf local` and the learner share."""
import pytest

from spf_core import trace
from spf_core.config import PRESETS, RunConfig, make_config
from spf_core.families import FAMILIES
from spf_core.loop import LocalTrainer
from spf_core.schedule import Aux, Pretrain, RlUpdates, Rollout
from spf_core.trainer import EvalGrid
from services.learner.evaluator import Evaluator

pytestmark = pytest.mark.quick

ENTRIES = [trace.Ingest("0", 3, "ab12"), trace.Ingest("remote-1", 0), Pretrain(10), RlUpdates(4), Aux(5),
           Aux(5, 120), trace.Resumed("f" * 64), trace.Restore("e" * 64), trace.Final("d" * 64)]


@pytest.mark.parametrize("entry", ENTRIES, ids=repr)
def test_every_entry_survives_the_codec(entry):
    assert trace.decode(trace.encode(entry, "td3")) == entry


def test_a_rollout_is_encoded_by_its_batches_references_and_decoded_to_them():
    refs = [trace.Ingest("0", 1, "aa"), trace.Ingest("1", 7, "bb")]
    op = trace.encode(Rollout(refs), "ppo")
    assert op == ["ppo", [["0", 1, "aa"], ["1", 7, "bb"]]]
    assert trace.decode(op) == Rollout(refs)


def test_the_wire_lists_of_older_recordings_decode():
    assert trace.decode(["sac", 3]) == RlUpdates(3) and trace.decode(["ingest", "0", 5]) == trace.Ingest("0", 5)
    assert trace.decode(["aux", 2]) == Aux(2) and trace.decode(["aux", 2, 9]) == Aux(2, 9)


@pytest.mark.parametrize("op", [[], ["bogus", 1], ["sac"], ["sac", -1], ["sac", 1.5], ["ingest", "0"],
                                ["ingest", 0, 1], ["ppo", [["0"]]], ["ppo", [["0", 1, "x"], 3]], ["final", ""],
                                ["final", 7], "sac", ["aux", 1, 2, 3], ["pretrain", True]])
def test_anything_else_is_refused(op):
    with pytest.raises(trace.TraceError):
        trace.decode(op)


def local_points(grid: EvalGrid, total: int, warmup: int) -> list[int]:
    """The loop's calls: after every env step, pre-trained from the warm-up's last step on; each point falls due
    at its own step (the policy evaluated is the one after that step's updates)."""
    points = []
    for step in range(1, total + 1):
        due = grid.due(step, pretrained=step >= warmup, final=step == total)
        assert due in ([], [step]), f"at step {step}: {due}"
        points += due
    return points


def learner_points(grid: EvalGrid, total: int, warmup: int, batch: int, lag: int) -> list[int]:
    """A learner's: batches of ``batch`` steps arrive, pre-training ends ``lag`` steps after the warm-up's last."""
    points, step = [], 0
    while step < total:
        step = min(step + batch, total)
        points += grid.due(step, pretrained=step >= warmup + lag)
    return points + grid.due(step, pretrained=True, final=True)


@pytest.mark.parametrize("algo", FAMILIES)
@pytest.mark.parametrize("preset", PRESETS)
def test_local_and_the_learner_evaluate_on_the_same_grid_for_every_preset(preset, algo):
    rc = make_config("Hopper-v5", algo, "spf", preset, overrides={"train": {"total_steps": 60_000}})
    total, warmup = rc.train.total_steps, rc.train.warmup_steps
    local = local_points(EvalGrid.for_run(rc), total, warmup)
    assert local == sorted(set(local)) and local[-1] == total
    assert local[0] == rc.train.eval_interval  # a point inside the warm-up evaluates the initial policy
    for batch, lag in ((1, 0), (64, 0), (500, 3000), (7, 1)):
        assert learner_points(Evaluator(rc, 11, 3).grid, total, warmup, batch, lag) == local, (batch, lag)


def test_an_off_grid_budget_gets_one_last_point_and_the_grid_is_the_learners_and_the_loops():
    rc = make_config("Pendulum-v1", "sac", "raw", "small", overrides={"train": {"total_steps": 4500}})
    assert local_points(EvalGrid.for_run(rc), 4500, 1000) == [2000, 4000, 4500]
    assert isinstance(LocalTrainer(rc).grid, EvalGrid) and isinstance(Evaluator(rc, 3, 1).grid, EvalGrid)


def test_a_config_recorded_before_the_compile_scope_reads_as_the_losses_it_compiled():
    resolved = make_config("Hopper-v5", "sac", "spf", "small", overrides={"train": {"compile": True}}).model_dump()
    del resolved["train"]["compile_scope"]
    assert RunConfig.recorded(resolved).train.compile_scope == "losses"
    assert RunConfig.recorded(make_config("Hopper-v5").model_dump()).train.compile_scope == "step"
