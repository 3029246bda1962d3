"""Experiment specs: the paper's experiment families as data, expanded into planned runs.

A spec is one TOML file in ``turret/experiments/specs/`` (or any path). It names

* ``tasks``: each a target robot with the sources a transfer method draws on;
* ``methods``: labelled method variants, each ``method`` (a registered training method)
  plus ``model`` (fields of that method's config; a transfer method's ``sources`` default
  to the task's), ``run`` (``RunConfig`` fields, e.g. ``ppo``) and optionally
  ``steps_factor`` (this method trains for that multiple of each scale's budget: a longer
  source next to the others, at every scale) and ``tasks`` (the targets it runs on, where
  not all: an ablation on one task);
* ``scales``: ``smoke`` (CI-sized), ``local`` (this machine) and ``paper`` (the paper's
  protocol), each with a budget, seeds, and optionally a subset of tasks and methods and
  ``run`` overrides;
* ``scratch``: the label that learns from scratch, against which ``turret report``
  computes transfer ratios;
* ``controls``: untrained ("noise") policies that methods read as sources, each a path
  with ``like`` (the trained policy it is an untrained copy of) and ``log_std``; the runner
  makes the missing ones before any run starts, so a spec plans and runs from any directory.

In a method's ``model`` and ``run`` strings, ``{target}`` stands for the task's target,
``{source}`` (or ``{source1}``, ``{source2}``, ...) for its first (K-th) source and
``{robot}`` (``{robotK}``) for the robot that source was trained on, so one method can name
a per-task path or source (``init_from = "{source}"``: fine-tune from the task's source;
``init_from = "{robot}-nervenet"``: from the zoo's NerveNet of the source's robot).

Planning builds every run's ``RunConfig`` and model config, so an unknown method, robot,
source or config field fails here, before anything trains. A planned run lives in
``OUT/TARGET/LABEL__sSEED``; the runner (``turret.experiments.runner``) recognises runs
that are already there.
"""

from __future__ import annotations

import copy
import dataclasses
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from turret.errors import ConfigError, TurretError
from turret.persist.config import RunConfig, from_dict, validate

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover (3.10)
    import tomli as tomllib

#: The shipped specs, one TOML file per experiment family.
SPEC_DIR = Path(__file__).resolve().parent / "specs"
SCALES = ("smoke", "local", "paper")


@dataclasses.dataclass(frozen=True)
class Control:
    """An untrained ("noise") policy a run reads as a source, made when missing: a fresh
    network of ``like``'s architecture and robot, seed 0, with ``like``'s normaliser (and
    log-std), as ``turret untrained --normaliser-from LIKE [--log-std-from LIKE]`` makes it."""

    path: str
    """Where it lives (relative paths: to the directory the grid runs from)."""
    like: str
    """The trained policy (zoo name or run directory) it is an untrained copy of."""
    log_std: bool = False
    """Also take ``like``'s log-std (the control of a fine-tune, which starts at it)."""


@dataclasses.dataclass(frozen=True)
class PlannedRun:
    """One run of a grid: what ``turret.algos.ppo.train`` gets, and where it sits."""

    task: str
    """Target robot (env id)."""
    label: str
    """Method variant's label in the spec (also the run directory's stem)."""
    seed: int
    run: RunConfig
    model: Any
    """The method's model config (``get_method(run.method).config_cls`` instance)."""
    controls: tuple[Control, ...] = ()
    """The spec's controls this run reads (the runner makes those that do not exist)."""

    @property
    def key(self) -> str:
        """``TARGET/LABEL__sSEED``: the run's path below the grid's output directory."""
        return f"{_safe(self.task)}/{self.label}__s{self.seed}"

    @property
    def total_steps(self) -> int:
        return self.run.num_updates * self.run.ppo.steps_per_update


@dataclasses.dataclass(frozen=True)
class ExperimentSpec:
    """A parsed spec file (see the module docstring for its keys)."""

    name: str
    about: str
    tasks: dict[str, tuple[str, ...]]
    """``{target: sources}``, in the file's order."""
    methods: dict[str, dict[str, Any]]
    """``{label: {"method": str, "model": dict, "run": dict, "steps_factor": float,
    "tasks": tuple | None}}`` (``tasks``: the targets the method runs on; None: all)."""
    scales: dict[str, dict[str, Any]]
    scratch: str | None
    path: Path
    controls: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    """``{path: {"like": str, "log_std": bool}}`` before templates are filled."""


def _safe(env_id: str) -> str:
    return env_id.replace("/", "_").replace("\\", "_")


def list_specs() -> list[str]:
    """Names of the shipped specs."""
    return sorted(p.stem for p in SPEC_DIR.glob("*.toml"))


def load_spec(name_or_path: str | Path) -> ExperimentSpec:
    """Reads a shipped spec by name, or a spec file by path.

    Raises:
        ConfigError: no such spec, invalid TOML, or keys missing or misspelt.
    """
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = SPEC_DIR / f"{name_or_path}.toml"
    if not path.is_file():
        raise ConfigError(
            f"unknown experiment {str(name_or_path)!r}; shipped ones: {', '.join(list_specs())} "
            "(or pass the path of a .toml spec)"
        )
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path} is not valid TOML: {e}") from e
    where = str(path)
    _check_keys(data, {"name", "about", "tasks", "methods", "scales", "scratch", "controls"}, where)
    tasks: dict[str, tuple[str, ...]] = {}
    for t in data.get("tasks", []):
        _check_keys(t, {"target", "sources"}, f"{where} [[tasks]]")
        if "target" not in t:
            raise ConfigError(f"{where}: every [[tasks]] entry needs a target")
        tasks[t["target"]] = tuple(t.get("sources", ()))
    methods = {}
    for label, m in data.get("methods", {}).items():
        _check_keys(
            m, {"method", "model", "run", "steps_factor", "tasks"}, f"{where} [methods.{label}]"
        )
        if "method" not in m:
            raise ConfigError(
                f"{where} [methods.{label}]: give the training method, e.g. method = 'ppo'"
            )
        if "total_timesteps" in m.get("run", {}):
            raise ConfigError(
                f"{where} [methods.{label}]: the budget is the scale's total_timesteps; give "
                "the method steps_factor (e.g. 1.5) to train it longer at every scale"
            )
        factor = m.get("steps_factor", 1.0)
        if isinstance(factor, bool) or not isinstance(factor, (int, float)) or not factor > 0:
            raise ConfigError(
                f"{where} [methods.{label}]: steps_factor must be a positive number (1.5: "
                f"1.5 times each scale's total_timesteps), got {factor!r}"
            )
        only = m.get("tasks")
        if only is not None and not (
            isinstance(only, list) and only and all(t in tasks for t in only)
        ):
            raise ConfigError(
                f"{where} [methods.{label}]: tasks must list some of the spec's targets "
                f"{list(tasks)}, got {only!r}"
            )
        methods[label] = {
            "method": m["method"],
            "model": m.get("model", {}),
            "run": m.get("run", {}),
            "steps_factor": float(factor),
            "tasks": tuple(only) if only is not None else None,
        }
    scales = data.get("scales", {})
    for scale, s in scales.items():
        if scale not in SCALES:
            raise ConfigError(f"{where}: unknown scale {scale!r}; scales are {', '.join(SCALES)}")
        _check_keys(
            s, {"total_timesteps", "seeds", "tasks", "methods", "run"}, f"{where} [scales.{scale}]"
        )
    if not tasks or not methods:
        raise ConfigError(f"{where}: a spec needs at least one [[tasks]] and one [methods.*] entry")
    scratch = data.get("scratch")
    if scratch is not None and scratch not in methods:
        raise ConfigError(
            f"{where}: scratch = {scratch!r} is not one of the methods {list(methods)}"
        )
    controls = {}
    for control, c in data.get("controls", {}).items():
        _check_keys(c, {"like", "log_std"}, f"{where} [controls.{control!r}]")
        if not isinstance(c.get("like"), str) or not isinstance(c.get("log_std", False), bool):
            raise ConfigError(
                f"{where} [controls]: {control!r} needs like = 'POLICY' (the trained policy it "
                "is an untrained copy of) and optionally log_std = true"
            )
        controls[control] = {"like": c["like"], "log_std": c.get("log_std", False)}
    name = data.get("name", path.stem)
    return ExperimentSpec(
        name, data.get("about", ""), tasks, methods, scales, scratch, path, controls
    )


def _check_keys(table: dict[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``over``, nested tables merged key by key."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


_TEMPLATE = re.compile(r"\{(source|robot)(\d*)\}")


def source_robot(source: str) -> str:
    """The robot (env id) a source policy was trained on, from its ``model.json``."""
    from turret.algos.loading import source_meta

    env = source_meta(source).get("env", {})
    if not isinstance(env, dict) or "env_id" not in env:
        raise ConfigError(f"source {source!r} records no robot (model.json has no env.env_id)")
    return env["env_id"]


def _fill(value: Any, target: str, sources: tuple[str, ...]) -> Any:
    """``value`` with the templates replaced in every string, at any depth: ``{target}``;
    ``{source}`` / ``{sourceK}``, the task's first / K-th source; ``{robot}`` / ``{robotK}``,
    the robot that source was trained on (``"{robot}-nervenet"``: that robot's NerveNet)."""
    if isinstance(value, str):

        def sub(m: re.Match) -> str:
            k = int(m.group(2) or 1)
            if not 1 <= k <= len(sources):
                has = f"only {len(sources)}" if sources else "no"
                raise ConfigError(
                    f"{value!r} names {m.group(0)}, but task {target!r} has {has} sources"
                )
            return sources[k - 1] if m.group(1) == "source" else source_robot(sources[k - 1])

        return _TEMPLATE.sub(sub, value.replace("{target}", target))
    if isinstance(value, dict):
        return {k: _fill(v, target, sources) for k, v in value.items()}
    if isinstance(value, list):
        return [_fill(v, target, sources) for v in value]
    return value


def _task_controls(spec: ExperimentSpec, target: str) -> dict[str, Control]:
    """The spec's controls with ``target``'s templates filled, by path; each ``like``
    resolved (an unknown policy fails here)."""
    from turret.algos.loading import resolve_source

    out = {}
    for path, c in spec.controls.items():
        try:
            filled = _fill(path, target, spec.tasks[target])
            like = _fill(c["like"], target, spec.tasks[target])
        except ConfigError:
            continue  # it names a source this task does not have: no method here reads it
        resolve_source(like)
        out[filled] = Control(filled, like, c["log_std"])
    return out


def scale_seeds(spec: ExperimentSpec, scale: str) -> list[int]:
    """The seeds ``spec`` lists at ``scale`` (seed 1 where it lists none)."""
    return list(spec.scales[scale].get("seeds", [1]))


def seeds_beyond_scale(spec: ExperimentSpec, scale: str, seeds: Sequence[int]) -> list[int]:
    """Those of ``seeds`` (in order, each once) that ``scale_seeds`` does not list: the
    extra seeds ``plan`` adds runs for."""
    listed = scale_seeds(spec, scale)
    return [x for x in dict.fromkeys(seeds) if x not in listed]


def plan(
    spec: ExperimentSpec,
    scale: str,
    out: str | Path,
    device: str | None = None,
    extra_seeds: Sequence[int] = (),
) -> list[PlannedRun]:
    """Every run of ``spec`` at ``scale``, configured and checked, in a stable order: by
    task, then seed, then method, so that a grid stopped early has every method at its
    first seeds.

    ``device`` (``RunConfig.device``) overrides the spec's for every run; it does not
    change which runs count as finished. ``extra_seeds`` not among the scale's seeds add
    runs after them, configured the same (a tighter confidence interval for a comparison
    that needs one, without editing the spec).

    Raises:
        ConfigError / UnknownEnvError / CheckpointError: unknown scale, method, robot,
            source, or an invalid config field; nothing has run.
    """
    from turret.algos.loading import resolve_source
    from turret.algos.policy import get_method
    from turret.envs.registry import resolve
    from turret.envs.robot_set import robot_names

    if scale not in spec.scales:
        raise ConfigError(
            f"experiment {spec.name!r} has no scale {scale!r}; it has {', '.join(spec.scales)}"
        )
    s = spec.scales[scale]
    tasks = s.get("tasks", list(spec.tasks))
    labels = s.get("methods", list(spec.methods))
    for kind, names, known in (("task", tasks, spec.tasks), ("method", labels, spec.methods)):
        unknown = [n for n in names if n not in known]
        if unknown:
            raise ConfigError(f"{spec.path} [scales.{scale}]: unknown {kind}(s) {unknown}")
    for target in tasks:
        for robot in robot_names(target) or (target,):  # a robot set: each of its robots
            resolve(robot)
        for source in spec.tasks[target]:
            resolve_source(source)
    seeds = scale_seeds(spec, scale) + seeds_beyond_scale(spec, scale, extra_seeds)
    out = Path(out)
    runs = []
    for target in tasks:
        controls = _task_controls(spec, target)
        for label in labels:
            only = spec.methods[label]["tasks"]
            if only is not None and target not in only:
                continue  # the method runs on some tasks only (an ablation on one)
            m = _fill(spec.methods[label], target, spec.tasks[target])
            method = get_method(m["method"])
            model = dict(m["model"])
            names = {f.name for f in dataclasses.fields(method.config_cls)}
            if "sources" in names and "sources" not in model:
                if not spec.tasks[target]:
                    raise ConfigError(
                        f"{spec.path}: method {label!r} needs sources; task {target!r} has none"
                    )
                model["sources"] = list(spec.tasks[target])
            read = [*model.get("sources", []), *filter(None, [m["run"].get("init_from")])]
            for source in read:
                if source not in controls:  # a control is made by the runner when missing
                    resolve_source(source)
            used = tuple(controls[s] for s in dict.fromkeys(read) if s in controls)
            try:
                model_cfg = from_dict(method.config_cls, model, saved=False)
            except (TypeError, ValueError) as e:
                raise ConfigError(f"{spec.path} [methods.{label}] model: {e}") from e
            run_fields = _merge(s.get("run", {}), m["run"])
            budget = s.get("total_timesteps", RunConfig.total_timesteps)
            budget = max(1, round(budget * m["steps_factor"]))
            for seed in seeds:
                fields = {
                    **run_fields,
                    "env": target,
                    "method": m["method"],
                    "seed": seed,
                    "total_timesteps": budget,
                    **({"device": device} if device is not None else {}),
                }
                p = PlannedRun(target, label, seed, None, model_cfg, used)  # type: ignore[arg-type]
                fields["run_dir"] = str(out / p.key)
                try:
                    run_cfg = from_dict(RunConfig, fields, saved=False)
                    validate(run_cfg)
                except TurretError:
                    raise
                except (TypeError, ValueError) as e:
                    raise ConfigError(f"{spec.path} [methods.{label}] run: {e}") from e
                runs.append(dataclasses.replace(p, run=run_cfg))
    runs.sort(key=lambda r: (tasks.index(r.task), seeds.index(r.seed)))  # stable: labels keep
    return runs
