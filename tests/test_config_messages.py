"""A bad value fails at start with one plain sentence: the field, what is allowed, what was given, how to
change it; not pydantic's own dump (its types and documentation URLs)."""
import pytest

from services.settings import ConfigError, load_settings

pytestmark = pytest.mark.quick


@pytest.mark.parametrize("flags,first_line", [
    ({"agent": {"preset": "huge"}},
     "bad configuration: agent.preset must be 'paper', 'cpu' or 'small', got 'huge' (change it with --preset or "
     "SPF_AGENT__PRESET)"),
    ({"learner": {"credit_window": 0}},
     "bad configuration: learner.credit_window must be greater than or equal to 1, got 0 (change it with "
     "SPF_LEARNER__CREDIT_WINDOW)"),
    ({"agent": {"overrides": {"sac": {"actor_lr": -1}}}},
     "bad configuration: sac.actor_lr must be greater than 0, got -1 (change it with --set sac.actor_lr=VALUE)"),
    ({"agent": {"overrides": {"sac": {"actr_lr": 1}}}},
     "bad configuration: sac.actr_lr is not a setting (did you mean sac.actor_lr?)"),
])
def test_a_bad_value_is_one_plain_sentence(flags, first_line):
    with pytest.raises(ConfigError) as info:
        load_settings(None, flags)
    assert str(info.value) == first_line


def test_spf_version():
    import subprocess
    import sys
    from importlib.metadata import version

    out = subprocess.run([sys.executable, "-m", "services.cli", "--version"], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == f"spf {version('spf')}", out.stdout + out.stderr


def test_spf_up_help_shows_the_recipe_defaults():
    import os
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "services.cli", "up", "--help"], capture_output=True, text=True,
                         timeout=60, env={**os.environ, "COLUMNS": "250", "TERM": "dumb"})
    assert out.returncode == 0, out.stderr
    for flag, default in (("env", "HalfCheetah-v5"), ("algo", "sac"), ("aux", "spf"), ("preset", "small"),
                          ("seed", "0"), ("device", "auto")):
        line = next(line for line in out.stdout.splitlines() if f"--{flag} " in line)
        assert f"[default: ({default}, unless --config or SPF_AGENT__{flag.upper()} sets it)]" in line, line
