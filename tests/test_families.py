"""Algorithm families: the registry is the one place that names an algorithm, and every family is complete."""
import re
from pathlib import Path
from typing import get_args

import pytest

from spf_core.agent import make_agent, make_policy
from spf_core.auxiliary import AUX_TASKS
from spf_core.config import AuxKind, RunConfig, make_config
from spf_core.families import FAMILIES, family
from spf_core.schedule import TrainingSchedule
from services.protocol import messages
from spf_core import trace

pytestmark = pytest.mark.quick

ROOT = Path(__file__).resolve().parent.parent
# A decision on the algorithm's name, or a name compared as a string: `cfg.algo == "ppo"`, `algo in (...)`.
DECISION = re.compile(r"(?<!for )\balgo\s*(==|!=|\bin\b|\bnot in\b)|(==|!=)\s*[\"'](" + "|".join(FAMILIES) + r")[\"']")


def decisions_on_the_algorithm(text: str) -> list[str]:
    return [line.strip() for line in text.splitlines() if DECISION.search(line)]


def test_no_code_outside_the_registry_asks_which_algorithm_it_runs():
    found = {}
    for path in sorted([*(ROOT / "spf_core").rglob("*.py"), *(ROOT / "services").rglob("*.py")]):
        if path.name == "families.py":
            continue
        lines = decisions_on_the_algorithm(path.read_text())
        if lines:
            found[str(path.relative_to(ROOT))] = lines
    assert not found, f"decide through spf_core.families (a family's attribute), not the algorithm's name: {found}"


def test_the_decision_pattern_finds_what_it_forbids():
    assert decisions_on_the_algorithm('if cfg.algo == "ppo":\nx = 1\nif rc.algo in ("sac", "td3"):\nkind != "td3"')
    assert len(decisions_on_the_algorithm('if cfg.algo == "ppo":\nx = 1\nif rc.algo in ("sac",):')) == 2
    assert not decisions_on_the_algorithm("agent = family(cfg.algo).agent_class()\nalgorithm = 'sac'\n"
                                           "runs = [f(algo) for algo in spec.algos]")


@pytest.mark.parametrize("name", FAMILIES)
def test_every_family_builds_an_agent_whose_policy_an_actor_can_load(name):
    cfg = make_config("Hopper-v5", name, "spf", "small")
    agent = make_agent(cfg, 11, 3)
    assert type(agent) is family(name).agent_class()
    policy = make_policy(cfg, 11, 3)
    assert {k: v.shape for k, v in policy.state_dict().items()} == \
        {k: v.shape for k, v in agent.policy.state_dict().items()}
    assert TrainingSchedule.for_run(cfg).on_policy == family(name).on_policy


def test_every_family_has_its_config_section_and_its_trace_name():
    for name, f in FAMILIES.items():
        assert name in RunConfig.model_fields, f"config.RunConfig has no section {name!r}"
        cfg = make_config("Hopper-v5", name)
        assert cfg.rl is getattr(cfg, name)
        assert (name in trace.RL_UPDATE_NAMES) == (not f.on_policy)
    messages.Trace(messages.Header("r", "learner", 0, 0.0), [["td3", 3], ["sac", 2], ["ppo", []]])  # accepted


AUX_DECISION = re.compile(r"kind\s*(==|!=|\bin\b)\s*[\"'(]+(" + "|".join(AUX_TASKS) + r")")


def test_no_code_outside_the_aux_registry_asks_which_auxiliary_task_it_runs():
    found = {}
    for path in sorted([*(ROOT / "spf_core").rglob("*.py"), *(ROOT / "services").rglob("*.py")]):
        if path.name in ("auxiliary.py", "config.py"):  # the registry and the classes' own variants; the config
            continue  # validates the Fourier kinds' edge rows before any torch module exists
        lines = [line.strip() for line in path.read_text().splitlines() if AUX_DECISION.search(line)]
        if lines:
            found[str(path.relative_to(ROOT))] = lines
    assert not found, f"ask spf_core.auxiliary.aux_task(kind) what the task declares: {found}"
    assert AUX_DECISION.search('if cfg.aux.kind == "raw":') and AUX_DECISION.search('kind in ("spf", "rewft")')


def test_every_aux_kind_of_the_config_is_registered_and_builds():
    assert set(AUX_TASKS) == set(get_args(AuxKind))
    for kind, task in AUX_TASKS.items():
        agent = make_agent(make_config("Hopper-v5", "sac", kind, "small"), 11, 3)
        assert type(agent.aux) is task.cls and agent.aux.trains == task.encoder


def test_an_unknown_algorithm_is_refused_with_the_known_ones_named():
    with pytest.raises(ValueError, match="sac, ppo, td3"):
        family("ddpg")
    with pytest.raises(ValueError, match="sac, ppo, td3"):
        make_config("Hopper-v5", "ddpg")
