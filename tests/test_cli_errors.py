"""Bad input on the command line gets one plain line naming the flag and a documented exit status, never a
traceback or pydantic's raw dump; the real `spf` app, in-process."""
from __future__ import annotations

import pytest
from typer.testing import CliRunner

from services.cli import app
from services.exit_codes import ExitCode

pytestmark = pytest.mark.quick


def spf(*args: str):
    return CliRunner().invoke(app, [str(a) for a in args])


def plain_error(result, code: int) -> str:
    """The one message of a refused command, after checking that it is nothing but that."""
    assert result.exit_code == code, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    assert "Traceback" not in result.output and "pydantic.dev" not in result.output, result.output
    assert "validation error" not in result.output, result.output
    return " ".join(result.output.split())


@pytest.mark.parametrize("command", ["local", "up", "learner", "sweep"])
def test_a_set_without_equals_names_the_flag(command, tmp_path):
    said = plain_error(spf(command, "--set", "sac.batch_size", "--out", tmp_path) if command in ("up", "sweep")
                       else spf(command, "--set", "sac.batch_size"), ExitCode.BAD_CONFIG)
    assert "--set 'sac.batch_size' must look like section.field=value" in said


@pytest.mark.parametrize("command", ["local", "up"])
def test_an_unknown_ablation_names_the_flag(command, tmp_path):
    said = plain_error(spf(command, "--ablation", "nope", *(["--out", tmp_path] if command == "up" else [])),
                       ExitCode.BAD_CONFIG)
    assert "--ablation" in said and "'nope'" in said and "SPF_AGENT__ABLATIONS__0" not in said


def test_a_bad_set_value_is_one_sentence_naming_the_set_that_changes_it(tmp_path):
    said = plain_error(spf("local", "--set", "sac.actor_lr=abc"), ExitCode.BAD_CONFIG)
    assert said == ("spf: bad configuration: sac.actor_lr must be a valid number, unable to parse string as a "
                    "number, got 'abc' (change it with --set sac.actor_lr=VALUE)")
    assert not list(tmp_path.iterdir())


def test_inspect_of_a_missing_file_says_it_does_not_exist(tmp_path):
    said = plain_error(spf("inspect", tmp_path / "nope.mcap"), ExitCode.UNREADABLE_INPUT)
    assert "nope.mcap does not exist" in said and "recover" not in said


def test_inspect_of_a_file_that_is_no_mcap_does_not_offer_recover(tmp_path):
    (tmp_path / "notes.mcap").write_text("not a recording")
    said = plain_error(spf("inspect", tmp_path / "notes.mcap"), ExitCode.UNREADABLE_INPUT)
    assert "is not an MCAP file" in said and "recover" not in said
