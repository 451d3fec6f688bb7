"""Which code a sweep runs: the git commit of the spf checkout, whether its tree was dirty, the packages.

A sweep records this in its spec when it starts and resumes a run only with the same code, so a
results table never silently mixes two versions of the learner. Each run also keeps the code of every
attempt in ``<run>/code.json``: a run resumed with --allow-code-change shows in the report as mixed.
"""
from __future__ import annotations

import hashlib
import json
import subprocess
import time
from importlib import metadata
from pathlib import Path

PACKAGES = ("torch", "numpy", "mujoco", "gymnasium", "eclipse-zenoh", "mcap", "pydantic")
CHECKOUT = Path(__file__).resolve().parents[2]
CODE_FILE = "code.json"  # per run: the code of each attempt (more than one distinct: the run is mixed)


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(CHECKOUT), *args], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout if out.returncode == 0 else None


def code_identity() -> dict:
    """``{"commit", "dirty", "diff_sha256", "packages"}``; commit None outside a git checkout."""
    commit = _git("rev-parse", "HEAD")
    diff = _git("diff", "HEAD", "--", "spf_core", "services") if commit else None
    return {"commit": commit.strip() if commit else None, "dirty": bool(diff),
            "diff_sha256": hashlib.sha256(diff.encode()).hexdigest() if diff else None,
            "packages": {name: _version(name) for name in PACKAGES}}


def _version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def describe(identity: dict | None) -> str:
    """``5931d3e`` / ``5931d3e+dirty(ab12cd34)`` / ``unknown``: a commit as people name it."""
    if not identity or not identity.get("commit"):
        return "unknown"
    short = identity["commit"][:12]
    return f"{short}+dirty({identity['diff_sha256'][:8]})" if identity.get("dirty") else short


def same_code(a: dict | None, b: dict | None) -> bool:
    """Same commit, same uncommitted changes to spf_core/ and services/, same package versions."""
    keys = ("commit", "dirty", "diff_sha256", "packages")
    return bool(a and b) and all(a.get(k) == b.get(k) for k in keys)


def record_code(folder: Path, identity: dict) -> None:
    """Append this attempt's code to ``<run>/code.json`` (one entry per attempt)."""
    path = folder / CODE_FILE
    try:
        attempts = json.loads(path.read_text())
    except (OSError, ValueError):
        attempts = []
    attempts.append({"code": describe(identity), "identity": identity, "unix_s": time.time()})
    path.write_text(json.dumps(attempts, indent=1))


def run_codes(folder: Path) -> list[str]:
    """The distinct codes a run's attempts ran (empty when unrecorded)."""
    try:
        return list(dict.fromkeys(a["code"] for a in json.loads((folder / CODE_FILE).read_text())))
    except (OSError, ValueError, KeyError, TypeError):
        return []
