"""The mutant catalogue applies to the current tree: every old text occurs exactly once in its file."""
from pathlib import Path

import pytest

from tests.mutant_catalogue import MUTANTS, Mutant

pytestmark = pytest.mark.quick

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("mutant", MUTANTS, ids=lambda m: m.name)
def test_every_mutant_applies_once_and_changes_its_file(mutant: Mutant):
    text = (ROOT / mutant.file).read_text()
    assert mutant.apply(text) != text
    assert mutant.file.startswith("spf_core/")
    assert mutant.symptom and "\n" not in mutant.symptom


def test_the_catalogue_has_at_least_25_uniquely_named_mutants():
    names = [m.name for m in MUTANTS]
    assert len(names) >= 25 and len(set(names)) == len(names)


def test_a_mutant_whose_text_is_gone_or_repeated_is_refused():
    with pytest.raises(ValueError, match="occurs 0 times"):
        Mutant("gone", "spf_core/sac.py", "no such text", "x", "s").apply("some code")
    with pytest.raises(ValueError, match="occurs 2 times"):
        Mutant("twice", "spf_core/sac.py", "a", "b", "s").apply("a a")
