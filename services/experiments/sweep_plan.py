"""What a sweep runs and where: the spec (algos x auxes x seeds on one task), its runs and their ids, each
run's recipe (the config file its `spf up --config` runs) checked before anything starts, and the folders.

A sweep lives in ``<data home>/spf/sweeps/<name>`` (or its --out): ``sweep.json`` (the spec and the code it
started with) and one folder per run, ``<run>/`` with its recipe, recordings, checkpoints and logs, and
``sweep-done.json`` once it finished (a finished run is skipped on resume; one with a checkpoint resumes).
For a batch system, `spf sweep plan` writes each run as one self-contained `spf up` line (``up_line``).
"""
from __future__ import annotations

import itertools
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

DONE_MARKER = "sweep-done.json"
SPEC_FILE = "sweep.json"
RECIPE_FILE = "recipe.json"  # <run>/recipe.json: the config its `spf up --config` runs


def data_home() -> Path:
    """``$XDG_DATA_HOME`` or ``~/.local/share``: where a user's sweeps live, outside any checkout."""
    return Path(os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share")


SWEEP_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]{0,63}\Z")  # a folder name: no separator, not hidden


def sweep_folder(name: str) -> Path:
    """``<data home>/spf/sweeps/<name>``: the default folder of the sweep called ``name`` (e.g. ``hopper-0.2m``)."""
    if not SWEEP_NAME.match(name):
        raise ValueError(f"invalid sweep name {name!r}: use 1-64 letters, digits, '.', '-' or '_', not starting "
                         f"with '.' (for example 'hopper-0.2m')")
    return data_home() / "spf" / "sweeps" / name


def default_name(spec: SweepSpec) -> str:
    """``Hopper-v5-sac``: the task and the algos, when the sweep is given no --name."""
    return run_id_for(spec.env, "-".join(spec.algos), "", 0).removesuffix("--s0")


def parse_seeds(text: str) -> list[int]:
    """``"0-2"`` -> [0, 1, 2]; ``"0,3,5-6"`` -> [0, 3, 5, 6]."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m or (m.group(2) is not None and int(m.group(2)) < int(m.group(1))):
            raise ValueError(f"--seeds {text!r}: use numbers and ranges such as 0-2 or 0,3,5-6")
        seeds.extend(range(int(m.group(1)), int(m.group(2) or m.group(1)) + 1))
    return list(dict.fromkeys(seeds))


def parse_list(text: str, what: str) -> list[str]:
    items = [x.strip() for x in text.split(",") if x.strip()]
    if not items:
        raise ValueError(f"--{what} {text!r} names nothing")
    return items


@dataclass
class SweepSpec:
    """What to run: the product algos x auxes x seeds on one task, and how."""

    env: str
    algos: list[str]
    auxes: list[str]
    seeds: list[int]
    steps: int | None = None
    preset: str = "small"
    actors: int = 2
    parallel: int = 1
    sets: list[str] = field(default_factory=list)
    ablations: list[str] = field(default_factory=list)
    tensorboard: str | None = None  # live event files go to <tensorboard>/<run-id>/
    checkpoint_every: int | None = None
    nice: int = 0
    grid: dict[str, list] = field(default_factory=dict)  # section.field -> its values: a variant per combination


@dataclass(frozen=True)
class PlannedRun:
    run_id: str
    algo: str
    aux: str
    seed: int
    ablations: tuple[str, ...] = ()
    grid: tuple[tuple[str, Any], ...] = ()  # this run's (section.field, value) of the sweep's --grid


def split_variant(token: str) -> tuple[str, tuple[str, ...]]:
    """``spf+mse`` -> (``spf``, (``mse``,)): an aux kind with this variant's own ablations."""
    aux, *ablations = token.split("+")
    return aux, tuple(ablations)


def run_id_for(env: str, algo: str, aux: str, seed: int) -> str:
    """``Hopper-v5-sac-spf-s0``: letters, digits, '-' and '_' only (it is a key-expression chunk)."""
    return re.sub(r"[^A-Za-z0-9_-]", "-", f"{env}-{algo}-{aux}-s{seed}")


def parse_grid(texts: list[str]) -> dict[str, list]:
    """``--grid sac.utd=0.25,0.5`` (repeatable) -> ``{"sac.utd": [0.25, 0.5]}``; each value parsed as JSON when
    it can be (numbers, true/false), else kept as text. Scalars only: a comma separates values."""
    from spf_core.config import parse_override

    grid: dict[str, list] = {}
    for text in texts:
        name, sep, values = text.partition("=")
        items = [v.strip() for v in values.split(",")]
        if not sep or "." not in name or not all(items) or len(set(items)) < len(items):
            raise ValueError(f"--grid {text!r} must look like section.field=a,b,c with distinct values, "
                             f"e.g. --grid sac.utd=0.25,0.5")
        if name.strip() in grid:
            raise ValueError(f"--grid {name.strip()} is given twice; give all its values in one --grid")
        grid[name.strip()] = [parse_override(f"value={v}")["value"] for v in items]
    return grid


def grid_points(grid: dict[str, list]) -> list[tuple[tuple[str, Any], ...]]:
    """Every combination of the grid's values (one empty point without a grid)."""
    return [tuple(zip(grid, combo)) for combo in itertools.product(*grid.values())]


def grid_label(point: tuple[tuple[str, Any], ...]) -> str:
    """``sac.utd=0.5``: how a grid point reads in run ids and the report's variant names."""
    return ", ".join(f"{name}={json.dumps(value) if not isinstance(value, str) else value}" for name, value in point)


def plan(spec: SweepSpec) -> list[PlannedRun]:
    """Seeds outermost, so that with --parallel 1 every variant has a first seed early."""
    return [planned_run(spec.env, algo, token, seed, point) for seed in spec.seeds for algo in spec.algos
            for token in spec.auxes for point in grid_points(spec.grid)]


def planned_run(env: str, algo: str, token: str, seed: int, point: tuple = ()) -> PlannedRun:
    aux, ablations = split_variant(token)
    variant = "-".join((aux, *ablations, *([grid_label(point).replace(", ", "-")] if point else [])))
    return PlannedRun(run_id_for(env, algo, variant, seed), algo, aux, seed, ablations, point)


def recipe(spec: SweepSpec, run: PlannedRun) -> dict:
    """The run's recipe as a service config (the run id, the agent, the learner's checkpoint interval): what
    `validate` checks is the file `spf up --config` runs (`write_recipe`), nothing translated twice."""
    from spf_core.config import deep_merge, parse_override

    agent: dict = {"env": spec.env, "algo": run.algo, "aux": run.aux, "preset": spec.preset, "seed": run.seed}
    if spec.steps is not None:
        agent["steps"] = spec.steps
    if spec.ablations or run.ablations:
        agent["ablations"] = [*spec.ablations, *run.ablations]
    for text in spec.sets:
        agent["overrides"] = deep_merge(agent.get("overrides", {}), parse_override(text))
    for name, value in run.grid:  # the grid point last: it is what tells this variant from the others
        agent["overrides"] = deep_merge(agent.get("overrides", {}), parse_override(f"{name}={json.dumps(value)}"))
    if run.grid:
        agent["variant_fields"] = [name for name, _ in run.grid]
    config: dict = {"run_id": run.run_id, "agent": agent}
    if spec.checkpoint_every is not None:
        config["learner"] = {"checkpoint_every": spec.checkpoint_every}
    return config


def write_recipe(folder: Path, spec: SweepSpec, run: PlannedRun) -> Path:
    """``<run>/recipe.json``: the config file the run's `spf up` starts from."""
    path = folder / RECIPE_FILE
    path.write_text(json.dumps(recipe(spec, run), indent=1))
    return path


def validate(spec: SweepSpec) -> dict[str, int]:
    """Resolve every run's recipe and check the task before anything starts; {run: total steps}.

    Raises ValueError naming the run and the problem."""
    from spf_core.envs import check_env

    from services.settings import ConfigError, load_settings

    check_env(spec.env)
    runs = plan(spec)
    if len({run.run_id for run in runs}) < len(runs):  # e.g. grid values that differ only in '.' against '-'
        raise ValueError(f"two runs of this sweep would share a run id: {sorted(r.run_id for r in runs)}")
    totals = {}
    for run in runs:
        try:
            totals[run.run_id] = load_settings(None, recipe(spec, run)).agent.resolve().train.total_steps
        except ConfigError as exc:
            raise ValueError(f"run {run.run_id}: {exc}") from exc
    return totals


def run_state(out: Path, run_id: str) -> str:
    """``done`` (finished in an earlier sweep), ``resume`` (has a checkpoint) or ``new``."""
    folder = out / run_id
    if (folder / DONE_MARKER).exists():
        return "done"
    if (folder / "checkpoints" / "latest.pt").exists():
        return "resume"
    return "new"


UP_AGENT_FLAGS = ("env", "algo", "aux", "preset", "seed", "steps")  # recipe fields with a flag of spf up's own


def up_line(spec: SweepSpec, run: PlannedRun, runs: str) -> str:
    """The run as one self-contained shell line, ``spf up --run-id ... --out <runs>`` (a line of `spf sweep plan`),
    for a batch system: its recipe as spf up's flags (``--set`` for every override), the variant's grid fields as
    ``SPF_AGENT__VARIANT_FIELDS`` before it; the line starts exactly the config the sweep would run."""
    import shlex

    config = recipe(spec, run)
    agent = dict(config.pop("agent"))
    args = ["spf", "up", "--run-id", config.pop("run_id")]
    args += [a for key in UP_AGENT_FLAGS if key in agent for a in (f"--{key}", str(agent.pop(key)))]
    args += [a for ablation in agent.pop("ablations", []) for a in ("--ablation", ablation)]
    args += [a for path, value in leaves(agent.pop("overrides", {})) for a in ("--set", f"{path}={set_value(value)}")]
    learner = dict(config.pop("learner", {}))
    if "checkpoint_every" in learner:
        args += ["--checkpoint-every", str(learner.pop("checkpoint_every"))]
    config.update({"learner": learner} if learner else {})
    variant_fields = agent.pop("variant_fields", [])
    if agent or config:  # a recipe field with no flag here would be lost on the batch system: refuse it
        raise ValueError(f"run {run.run_id}: no spf up flag for {sorted(agent) + sorted(config)}")
    tensorboard = ["--tensorboard", spec.tensorboard] if spec.tensorboard else []
    args += ["--actors", str(spec.actors), "--out", runs, *tensorboard]
    prefix = [f"SPF_AGENT__VARIANT_FIELDS={shlex.quote(json.dumps(variant_fields))}"] if variant_fields else []
    return " ".join([*prefix, shlex.join(args)])


def leaves(tree: dict, where: str = "") -> list[tuple[str, Any]]:
    """``{"sac": {"utd": 0.5}}`` -> ``[("sac.utd", 0.5)]``: the dotted path of every value of nested overrides."""
    return [pair for key, value in tree.items()
            for pair in (leaves(value, f"{where}{key}.") if isinstance(value, dict) else [(f"{where}{key}", value)])]


def set_value(value: Any) -> str:
    """A ``--set`` value that parses back to ``value``: text as itself unless it would read as JSON, else JSON."""
    if isinstance(value, str):
        try:
            json.loads(value)
        except ValueError:
            return value
    return json.dumps(value, separators=(",", ":"))
