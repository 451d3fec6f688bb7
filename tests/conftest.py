"""Before any test module imports torch: OpenMP's idle threads sleep, as in every spf process (spf_core/__init__.py)."""
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest  # noqa: E402

from tests.recorded_run import RUN, RecordedRun, record_run  # noqa: E402


@pytest.fixture(scope="session")
def recorded_run(tmp_path_factory) -> RecordedRun:
    """The shared small recorded run (tests/recorded_run.py)."""
    return record_run(tmp_path_factory, RUN, seed=0)


def pytest_collection_modifyitems(config, items):
    """Slow tests first: under ``pytest -n`` (scripts/test.sh) the long ones then start while the other worker
    has the rest to do, instead of one of them running alone at the end. Modules whose tests share one
    expensive run carry ``xdist_group`` marks, and ``--dist loadgroup`` gives each group to one worker."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)  # stable: file order otherwise
