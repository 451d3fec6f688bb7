"""The docs build: every page of mkdocs.yml's nav exists and no link in docs/ is broken (mkdocs --strict),
every relative link of the README names a file of the repository, and the README's listing of services/ names
every module there and nothing else."""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.quick


def test_the_docs_build_strictly(tmp_path):
    out = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(tmp_path / "site")],
                         cwd=ROOT, capture_output=True, text=True, timeout=120,
                         env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert (tmp_path / "site" / "concepts" / "index.html").exists()


def test_every_relative_link_of_the_readme_names_a_file():
    text = (ROOT / "README.md").read_text()
    targets = [t.split("#")[0] for t in re.findall(r"\]\(([^)\s]+)\)", text) if "://" not in t]
    missing = [t for t in targets if t and not (ROOT / t).exists()]
    assert targets and not missing, missing


def readme_services_listing() -> list[str]:
    """The paths, relative to services/, that the README's folder listing of services/ names (the fenced
    block under ``services/`` in its architecture section), one entry a line, its path first."""
    text = (ROOT / "README.md").read_text()
    architecture = text.split("\n## Architecture\n", 1)[1].split("\n## ", 1)[0]
    block = re.search(r"```\n\s*services/\n(.*?)\n\s*```", architecture, re.S)
    assert block, "README.md's architecture section has no fenced listing of services/"
    return [line.split()[0] for line in block.group(1).splitlines() if line.strip()]


def test_the_readmes_services_listing_names_every_module_and_nothing_else():
    listed = readme_services_listing()
    modules = {path.relative_to(ROOT / "services").as_posix() for path in (ROOT / "services").rglob("*.py")
               if path.name not in ("__init__.py", "__main__.py")}
    missing, unknown = sorted(modules - set(listed)), sorted(set(listed) - modules)
    assert not missing and not unknown, (f"README.md's listing of services/: add a line for each of {missing}; "
                                         f"{unknown} are not files of services/")
    assert len(listed) == len(set(listed)), f"listed twice: {sorted({p for p in listed if listed.count(p) > 1})}"
