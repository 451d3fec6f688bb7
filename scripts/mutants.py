"""Run the semantic mutants of spf_core (tests/mutant_catalogue.py) against a test selection.

A copy of the tree (spf_core, services, tests, pyproject.toml) goes to a temporary directory; each mutant
is applied there alone, the selection runs with that copy first on the import path, and the tests that fail
are recorded. A mutant no test kills is a gap in the suite. The table goes to docs/results/mutants.md.

    python scripts/mutants.py                       # the fast selection below, every mutant (a few minutes)
    python scripts/mutants.py --only sac-gamma-0.9  # one or more mutants by name
    python scripts/mutants.py --full -n 2           # the whole default suite per mutant (hours)
    python scripts/mutants.py --tests tests/test_analytic_dtft.py --out analytic-mutants.md  # a selection of your own

Tier of a mutant: `quick` when a test marked quick kills it, `default` when only the rest of the selection
does, `SURVIVED` when none does.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.mutant_catalogue import MUTANTS, Mutant  # noqa: E402

# The spf_core unit and structural tests that need no learning run: seconds in all.
FAST_SELECTION = ["tests/test_fourier.py", "tests/test_buffers.py", "tests/test_numpy_policy.py",
                  "tests/test_ppo_update.py", "tests/test_fidelity.py", "tests/test_train_modes.py",
                  "tests/test_spf_structure.py", "tests/test_rl_structure.py", "tests/test_td3.py",
                  "tests/test_core_updates.py", "-k", "not every_variant_trains"]
COPIED = ("spf_core", "services", "tests", "pyproject.toml")
CATALOGUE_TEST = "tests/test_mutant_catalogue.py"


def copy_tree(dest: Path) -> None:
    for name in COPIED:
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(src, dest / name)


def run_selection(tree: Path, selection: list[str], report: Path, extra: list[str]) -> tuple[int, list[str]]:
    """(pytest's exit code, the node ids that failed or errored)."""
    env = {**os.environ, "PYTHONPATH": str(tree), "PYTHONDONTWRITEBYTECODE": "1"}
    # The catalogue's own test fails under every mutant (its old text is gone): it would kill them all.
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--junitxml={report}",
           f"--ignore={CATALOGUE_TEST}", *extra, *selection]
    proc = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
    return proc.returncode, failed_tests(report) if report.exists() else ["<no report: " + proc.stderr[-300:] + ">"]


def failed_tests(report: Path) -> list[str]:
    failed = []
    for case in ET.parse(report).getroot().iter("testcase"):
        if case.find("failure") is not None or case.find("error") is not None:
            module = case.get("classname", "").replace(".", "/")
            failed.append(f"{module}.py::{case.get('name')}")
    return failed


def quick_tests(tree: Path, selection: list[str]) -> set[str]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--collect-only",
                          "-m", "quick", *selection], cwd=tree, env=env, capture_output=True, text=True).stdout
    return {line.strip() for line in out.splitlines() if "::" in line}


def tier(failed: list[str], quick: set[str]) -> str:
    if not failed:
        return "SURVIVED"
    return "quick" if any(t in quick for t in failed) else "default"


def machine() -> str:
    """The CPU model and the cores this process may use, for the record of a measurement."""
    model = "unknown CPU"
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        model = next((line.split(":", 1)[1].strip() for line in cpuinfo.read_text().splitlines()
                      if line.startswith("model name")), model)
    return f"{model}, {len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else os.cpu_count()} cores"


def table(rows: list[tuple[Mutant, list[str], str]], command: str, seconds: float) -> str:
    lines = ["# Semantic mutants of spf_core", "",
             "Each row: one mutant of `tests/mutant_catalogue.py` applied alone, the tests of the selection that "
             "failed under it, and the tier that caught it (docs/testing.md). Written by `scripts/mutants.py`.", "",
             f"Command: `{command}`, {time.strftime('%Y-%m-%d', time.gmtime())}, {machine()}: {len(rows)} mutants "
             f"in {seconds:.0f} s (one pytest per mutant, shared cores).", "",
             "| mutant | file | expected symptom | failing tests | tier |", "|---|---|---|---|---|"]
    for m, failed, t in rows:
        names = "<br>".join(f"`{f.removeprefix('tests/')}`" for f in failed) or "none"
        symptom = m.symptom.replace("|", "\\|")  # a |A| would end the cell
        lines.append(f"| `{m.name}` | `{m.file.removeprefix('spf_core/')}` | {symptom} | {names} | {t} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", nargs="+", help="mutant names (default: all)")
    p.add_argument("--full", action="store_true", help="run the whole default suite (tests/) per mutant")
    p.add_argument("--tests", nargs="+", help="a test selection of your own (paths, -k ...) instead of the fast one")
    p.add_argument("--out", type=Path, default=ROOT / "docs/results/mutants.md")
    args, extra = p.parse_known_args()
    chosen = [m for m in MUTANTS if not args.only or m.name in args.only]
    if args.only and len(chosen) != len(set(args.only)):
        raise SystemExit(f"unknown mutants: {sorted(set(args.only) - {m.name for m in chosen})}")
    selection = [t for t in args.tests or (["tests"] if args.full else FAST_SELECTION) if CATALOGUE_TEST not in t]
    t0, rows = time.monotonic(), []
    with tempfile.TemporaryDirectory(prefix="spf-mutants-") as tmp:
        tree = Path(tmp) / "tree"
        copy_tree(tree)
        code, failed = run_selection(tree, selection, Path(tmp) / "baseline.xml", extra)
        if code != 0:
            raise SystemExit(f"the selection fails without a mutant: {failed}")
        quick = quick_tests(tree, selection)
        for m in chosen:
            original = m.apply_in(tree)
            try:
                _, failed = run_selection(tree, selection, Path(tmp) / f"{m.name}.xml", extra)
            finally:
                (tree / m.file).write_text(original)
            rows.append((m, failed, tier(failed, quick)))
            print(f"{m.name:40s} {tier(failed, quick):9s} {len(failed)} failed", flush=True)
    command = "python scripts/mutants.py " + " ".join(sys.argv[1:])
    args.out.write_text(table(rows, command.strip(), time.monotonic() - t0))
    survivors = [m.name for m, _, t in rows if t == "SURVIVED"]
    print(f"{len(rows) - len(survivors)} of {len(rows)} killed; survivors: {survivors or 'none'}")
    return 1 if survivors else 0


if __name__ == "__main__":
    sys.exit(main())
