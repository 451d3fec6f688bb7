#!/usr/bin/env bash
# mutmut on the algorithms: spf_core/fourier.py, sac.py, ppo.py and the target path of auxiliary.py, against the
# quick algorithm tests and tests/test_fidelity.py (docs/testing.md, "mutmut on the algorithms").
#
#   bash scripts/mutmut_algorithms.sh                  # generate, run every mutant, print the score and survivors
#   bash scripts/mutmut_algorithms.sh --fresh          # forget the previous results first
#   bash scripts/mutmut_algorithms.sh --report         # only the score and survivors of the last run
#   bash scripts/mutmut_algorithms.sh 'spf_core.fourier.x_fourier_td_target__mutmut_2*'  # rerun these mutants only
#
# mutmut 3 reads its settings from pyproject.toml's [tool.mutmut], which measures the credit modules; this
# script runs it in a copy of the tree (build/mutmut-algorithms, or $SPF_MUTMUT_DIR) whose pyproject.toml
# carries the section below instead, so the two runs never share settings or results. Needs the mutation
# extra (pip install -e ".[dev,mutation]"); $PYTHON picks the interpreter (default .venv/bin/python).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
work=${SPF_MUTMUT_DIR:-$root/build/mutmut-algorithms}
python=${PYTHON:-$root/.venv/bin/python}
mutmut=$(dirname "$python")/mutmut
fresh=0 report_only=0 only=()
for arg in "$@"; do
    case $arg in
        --fresh) fresh=1 ;;
        --report) report_only=1 ;;
        -*) echo "unknown option: $arg" >&2; exit 2 ;;
        *) only+=("$arg") ;;
    esac
done

# One torch thread per mutant: each mutant's tests run in a process forked from mutmut's, and OpenMP threads
# started before a fork neither survive it nor share a 2-core machine with a second worker well.
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE PYTHONDONTWRITEBYTECODE=1
unset PYTHONPATH  # the copy under mutants/ must be the only spf_core on the path

# Only auxiliary.py's target path is measured: the TD target, the signal it is built from, the target networks'
# batch statistics, and the EMA with the main-loop clock that schedules it (the encoders, predictors, losses
# and regression tasks are the catalogue's and the learning tests' business).
patterns=(
    'spf_core.fourier.*'
    'spf_core.sac.*'
    'spf_core.ppo.*'
    'spf_core.auxiliary.x_batch_statistics_only__mutmut_*'
    'spf_core.auxiliary.xǁAuxiliaryǁupdate__mutmut_*'
    'spf_core.auxiliary.xǁFourierSequenceǁsignal__mutmut_*'
    'spf_core.auxiliary.xǁFourierSequenceǁtarget_modules__mutmut_*'
    'spf_core.auxiliary.xǁFourierSequenceǁtd_target__mutmut_*'
    'spf_core.auxiliary.xǁFourierSequenceǁupdate_targets__mutmut_*'
)

prepare() {
    mkdir -p "$work"
    "$python" - "$root" "$work" <<'EOF'
import re
import shutil
import sys
from pathlib import Path

root, work = Path(sys.argv[1]), Path(sys.argv[2])
SECTION = '''[tool.mutmut]
source_paths = ["spf_core/"]
only_mutate = ["spf_core/fourier.py", "spf_core/auxiliary.py", "spf_core/sac.py", "spf_core/ppo.py"]
also_copy = ["tests/", "services/"]
# The quick algorithm tests and the fidelity tests: a few seconds a mutant. test_analytic_dtft.py is left out:
# its fixtures train for a minute and a half, which mutmut would repeat in every mutant's process.
pytest_add_cli_args_test_selection = ["tests/test_fourier.py", "tests/test_fidelity.py", "tests/test_spf_structure.py",
    "tests/test_rl_structure.py", "tests/test_train_modes.py", "tests/test_ppo_update.py", "tests/test_buffers.py",
    "tests/test_numpy_policy.py", "tests/test_core_updates.py", "-k", "not every_variant_trains"]
pytest_add_cli_args = ["-p", "no:cacheprovider", "-q"]
use_git_change_detection = false
'''


def write_if_changed(path: Path, text: str) -> None:
    """Unchanged files keep their mtime, so mutmut keeps their mutants and results."""
    if not path.exists() or path.read_text() != text:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def undecorate_no_grad(text: str) -> str:
    """`@torch.no_grad()` on a method -> a `with torch.no_grad():` around its body, the same behaviour.

    mutmut leaves every decorated function alone, and the EMA steps (Polyak, the SPF targets') are the ones
    decorated so. The decorator's line becomes the `with` line, so the body keeps its line numbers."""
    lines, out, i = text.split("\n"), [], 0
    while i < len(lines):
        m = re.fullmatch(r"( *)@torch\.no_grad\(\)", lines[i])
        if not m or not lines[i + 1].lstrip().startswith("def ") or not lines[i + 1].endswith(":"):
            out.append(lines[i])
            i += 1
            continue
        indent = m.group(1)
        out += [lines[i + 1], indent + "    with torch.no_grad():"]
        i += 2
        while i < len(lines) and (not lines[i].strip() or lines[i].startswith(indent + "    ")):
            out.append("    " + lines[i] if lines[i].strip() else lines[i])
            i += 1
    return "\n".join(out)


for package in ("spf_core", "services", "tests"):
    for src in (root / package).rglob("*"):
        if src.is_file() and "__pycache__" not in src.parts and src.suffix != ".pyc":
            text = src.read_text() if src.suffix in (".py", ".json", ".toml", ".yaml", ".txt", ".md") else None
            dest = work / src.relative_to(root)
            if text is None:
                if not dest.exists() or dest.read_bytes() != src.read_bytes():
                    dest.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(src, dest)
                continue
            write_if_changed(dest, undecorate_no_grad(text) if package == "spf_core" else text)
pyproject = (root / "pyproject.toml").read_text()
section = re.search(r"^\[tool\.mutmut\]\n", pyproject, re.M)
head, tail = pyproject[:section.start()], pyproject[section.end():]
rest = re.search(r"^\[", tail, re.M)
write_if_changed(work / "pyproject.toml", head + SECTION + (tail[rest.start():] if rest else ""))
EOF
}

report() {
    "$python" - "$work" "${patterns[@]}" <<'EOF'
import fnmatch
import json
import sys
from collections import Counter
from pathlib import Path

work, patterns = Path(sys.argv[1]), sys.argv[2:]
# mutmut's verdicts by exit code (mutmut/stats.py); its score counts a timeout as a kill, and so does this one.
STATUS = {1: "killed", 3: "killed", 0: "survived", 5: "no tests", 33: "no tests", None: "not checked",
          36: "timeout", -24: "timeout", 24: "timeout", 152: "timeout", 255: "timeout"}
counts, survivors = Counter(), []
for meta in sorted((work / "mutants" / "spf_core").glob("*.py.meta")):
    module = meta.name.removesuffix(".py.meta")
    for name, code in json.loads(meta.read_text())["exit_code_by_key"].items():
        if any(fnmatch.fnmatch(name, p) for p in patterns):
            status = STATUS.get(code, f"exit code {code}")
            counts[module, status] += 1
            counts[module, "total"] += 1
            if status in ("survived", "no tests"):
                survivors.append(f"{name} ({status})")
modules = sorted({m for m, _ in counts})
for module in [*modules, "all"]:
    mine = Counter()
    for (m, status), n in counts.items():
        if module in (m, "all"):
            mine[status] += n
    total, killed = mine.pop("total"), mine["killed"] + mine["timeout"]
    rest = ", ".join(f"{n} {s}" for s, n in sorted(mine.items()) if s != "killed")
    print(f"{module:10s} {killed:4d} of {total:4d} killed ({100 * killed / max(total, 1):.1f}%)  {rest}")
print(f"{len(survivors)} not killed (mutmut show NAME, run in {work}):")
for name in survivors:
    print("  " + name)
EOF
}

if [ "$report_only" = 0 ]; then
    [ "$fresh" = 1 ] && rm -rf "$work"
    prepare
    cd "$work"
    # One worker: the tests of one mutant already fill a core.
    # A mutant named here is run again even with a result (mutmut's rule), so each run measures the tree as it is.
    [ ${#only[@]} -gt 0 ] || only=("${patterns[@]}")
    "$mutmut" run --max-children 1 "${only[@]}"  # exits 0 with survivors: a failure here is a broken setup
fi
report
