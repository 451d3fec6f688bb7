"""The example config file of the README (examples/hopper-sac-spf.toml): read by the loader `--config` uses,
every key a real setting, and passing the checks `spf up` makes before it starts anything."""
from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import BaseModel

from services.cli.services import settings_or_exit
from services.settings import ServiceConfig, read_config_file
from spf_core.config import RunConfig

pytestmark = pytest.mark.quick

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "hopper-sac-spf.toml"


def unknown_keys(values: dict, model: type[BaseModel], where: str = "") -> list[str]:
    """The dotted keys of ``values`` that are no field of ``model`` (``agent.overrides`` against RunConfig)."""
    unknown = []
    for key, value in values.items():
        path = f"{where}{key}"
        field = model.model_fields.get(key)
        if field is None:
            unknown.append(path)
        elif path == "agent.overrides":
            unknown += unknown_keys(value, RunConfig, "")
        elif isinstance(value, dict) and isinstance(field.annotation, type) and issubclass(field.annotation, BaseModel):
            unknown += unknown_keys(value, field.annotation, f"{path}.")
    return unknown


def test_every_key_of_the_example_config_is_a_real_setting():
    values = read_config_file(EXAMPLE)
    assert unknown_keys(values, ServiceConfig) == []
    assert {"run_id", "agent", "learner", "actor"} <= set(values)


def test_the_example_config_passes_what_spf_up_checks_before_it_starts():
    cfg = settings_or_exit(str(EXAMPLE), {})  # file < SPF_* < flags, validated, recipe resolved, task checked
    rc = cfg.agent.resolve()
    assert (cfg.run_id, rc.train.env_id, rc.algo, rc.aux.kind, rc.preset) == ("hopper-sac-spf-s0", "Hopper-v5", "sac",
                                                                              "spf", "cpu")
    assert rc.train.total_steps == 200_000 and rc.train.eval_interval == 5000 and cfg.learner.keep_checkpoints == 3
    assert settings_or_exit(str(EXAMPLE), {"agent": {"seed": 1}}).agent.seed == 1  # a flag wins over the file


def test_the_readme_points_at_the_example_config():
    assert f"--config {EXAMPLE.relative_to(REPO)}" in (REPO / "README.md").read_text()
