"""A spec expanded into tasks: one per artifact (or per batch of seeds), with the tasks it needs.

    demonstrators(env) -> pool(env) -> annotation(env, α) -> estimate(env, α, estimator)   Figure 3
                                                         -> train(env, α, method[, ε]; seeds)

(a skyline's train task is one per env where its data are the same at every α: :func:`trains_once`).

Each task runs stages through :mod:`vpil_data.api`, so work that two tasks (or two sweeps, or
``vpil demo``) share is made once: a stage with the same config and inputs finds the artifact
it made before. :func:`execute` runs one task; on a lookup-only store it finds instead of
making (:meth:`Store.lookup_only`), which is how ``--dry-run`` and ``vpil report`` see what exists.
"""

from __future__ import annotations

import dataclasses
import time
import traceback
from dataclasses import dataclass

from vpil_data import api
from vpil_data.artifacts.store import NotInStore, Store
from vpil_data.errors import InputError
from vpil_data.imitation import registry
from vpil_data.imitation.adversarial import AdversarialConfig
from vpil_data.imitation.method import GIVEN
from vpil_data.kinds import Demonstrators
from vpil_data.stages.annotate import FIXED_SIZE_MODES
from vpil_data.stages.base import Diverged, no_progress
from vpil_data.stages.train import row_capacity
from vpil_data.sweeps.spec import SweepSpec
from vpil_data.sweeps.spec import train_config as spec_train_config

STAGES = ("demonstrators", "pool", "annotation", "estimate", "train")


@dataclass(frozen=True)
class Task:
    """One unit of a sweep.

    Attributes:
        key: a stable, readable id (``train Hopper-v5 α=0.1 compiler seeds=0,1``).
        stage: one of :data:`STAGES`.
        depends: the key of the task whose artifact this one reads (none for demonstrators).
        env_id, alpha, method, estimator, epsilon, seeds: the cell's coordinates that apply.
        annotation_seed: an annotation's (and its estimates') seed, where it is not the spec's
            ``data_seed`` (Figure 3's further annotations).
        also_at: the further α whose cell this train task is (:func:`trains_once`).
    """

    key: str
    stage: str
    depends: str | None
    env_id: str
    alpha: float | None = None
    method: str | None = None
    estimator: str | None = None
    epsilon: float = 0.0
    seeds: tuple[int, ...] = ()
    annotation_seed: int | None = None
    also_at: tuple[float, ...] = ()


@dataclass
class Outcome:
    """What running (or looking up) one task gave.

    ``status``: ``done``, ``failed``, or ``missing`` (lookup only). ``refs`` per seed for a
    train task (a seed that diverged is in ``errors`` instead), else one under ``""``.
    """

    key: str
    status: str
    refs: dict[str, str] = dataclasses.field(default_factory=dict)
    errors: dict[str, str] = dataclasses.field(default_factory=dict)
    reused: bool = False
    env_steps: int = 0
    seconds: float = 0.0

    @property
    def ref(self) -> str:
        return self.refs[""]


def trains_once(spec: SweepSpec, method: str) -> bool:
    """Whether ``method``'s cell is one per env, trained at the smallest α and standing for every
    α: a skyline's demonstrations are as many of the env's pool's expert-tier episodes as Γ+ has
    trajectories, and with an annotator whose Γ+ size does not depend on α the draws are the same."""
    return registry.get(method).skyline and spec.mode in FIXED_SIZE_MODES


def expand(spec: SweepSpec) -> list[Task]:
    """Every task of the grid, each after the task it depends on."""
    spec.validate()
    tasks: list[Task] = []
    seeds = tuple(spec.seeds)
    first = min(spec.alphas)  # not the spec's order, which a journal's spec compares without
    for env_id in spec.envs:
        made_by = Task(f"demonstrators {env_id}", "demonstrators", None, env_id)
        pool = Task(f"pool {env_id}", "pool", made_by.key, env_id)
        tasks += [made_by, pool]
        for alpha in spec.alphas:
            annotation = Task(f"annotation {env_id} α={alpha:g}", "annotation", pool.key, env_id, alpha)
            tasks.append(annotation)
            tasks += [Task(f"estimate {env_id} α={alpha:g} {estimator}", "estimate", annotation.key, env_id, alpha,
                           estimator=estimator) for estimator in spec.estimators]
            for seed in range(spec.data_seed + 1, spec.data_seed + spec.estimate_seeds):  # Figure 3's further draws
                drawn = Task(f"annotation {env_id} α={alpha:g} seed={seed}", "annotation", pool.key, env_id, alpha,
                             annotation_seed=seed)
                tasks += [drawn] + [Task(f"estimate {env_id} α={alpha:g} {estimator} seed={seed}", "estimate", drawn.key,
                                         env_id, alpha, estimator=estimator, annotation_seed=seed)
                                    for estimator in spec.estimators]
            cells = [(method, 0.0) for method in spec.methods if alpha == first or not trains_once(spec, method)]
            if alpha in spec.figure4_alphas:
                cells += [(registry.NOISY_ALPHA, epsilon) for epsilon in spec.noise if epsilon != 0.0]
            for method, epsilon in cells:
                noise = f" ε={epsilon:+g}" if epsilon else ""
                also_at = tuple(a for a in spec.alphas if a != first) if trains_once(spec, method) else ()
                tasks.append(Task(f"train {env_id} α={alpha:g} {method}{noise} seeds={','.join(map(str, seeds))}",
                                  "train", annotation.key, env_id, alpha, method, epsilon=epsilon, seeds=seeds,
                                  also_at=also_at))
    return tasks


def train_config(spec: SweepSpec, task: Task, annotation: str) -> api.TrainConfig:
    """The :class:`TrainConfig` of a train task's seeds (the seed set per seed by run_seeds)."""
    steps = spec.steps_for(task.env_id)
    alpha = task.alpha + task.epsilon if registry.get(task.method).alpha == GIVEN else None
    adversarial = AdversarialConfig(ppo=spec.ppo_config())
    return spec_train_config(spec, annotation, task.method, steps, adversarial, task.env_id, alpha=alpha,
                             eval_every=max(1, steps // spec.eval_points))


def execute(task: Task, spec: SweepSpec, store: Store, parent: str | None) -> Outcome:
    """Run (or, on a lookup-only store, find) one task; never raises for the task's own failures.

    Args:
        parent: the ref of the artifact of the task this one depends on.
    """
    start = time.perf_counter()
    try:
        outcome = _execute(task, spec, store, parent)
    except NotInStore:
        outcome = Outcome(task.key, "missing")
    except Exception as error:  # noqa: BLE001 - a failing cell is recorded, the others go on
        outcome = Outcome(task.key, "failed", errors={"": _one_line(error)})
    outcome.seconds = round(time.perf_counter() - start, 2)
    return outcome


def _execute(task: Task, spec: SweepSpec, store: Store, parent: str | None) -> Outcome:
    seed = spec.data_seed if task.annotation_seed is None else task.annotation_seed
    if task.stage == "demonstrators":
        named = dict(spec.demonstrators).get(task.env_id)
        if named is not None:
            given = Demonstrators.resolve(store, named)
            if given.env.env_id != task.env_id:
                raise InputError(f"demonstrators {named} are of {given.env.env_id}, not of {task.env_id}")
            return Outcome(task.key, "done", {"": given.ref}, reused=True)
        result = api.demonstrators_for(task.env_id, spec.demonstrator_steps, seed, store, no_progress)
    elif task.stage == "pool":
        result = api.run(api.CollectConfig(parent, spec.episodes, seed=seed), store)
    elif task.stage == "annotation":
        result = api.run(api.AnnotateConfig(parent, task.alpha, spec.n_trajectories, mode=spec.mode,
                                            flip_rate=spec.flip_rate, seed=seed), store)
    elif task.stage == "estimate":
        result = api.run(spec.estimate_config(parent, task.estimator, seed), store)
    elif task.stage == "train":
        config = train_config(spec, task, parent)
        if store.looking_only:  # seed by seed: a sweep still running has some of a cell's seeds
            return _find_seeds(task, config, store)
        results = api.run_seeds(config, task.seeds, store, continue_saved=True)  # a stopped cell goes on
        outcome = Outcome(task.key, "done", reused=all(not isinstance(r, Diverged) and r.reused for r in results))
        for seed_value, result in zip(task.seeds, results):
            if isinstance(result, Diverged):
                outcome.errors[str(seed_value)] = _one_line(result)
            else:
                outcome.refs[str(seed_value)] = result.artifact.ref
                outcome.env_steps += 0 if result.reused else result.artifact.metrics.env_steps
        if outcome.errors and not outcome.refs:
            outcome.status = "failed"
        return outcome
    else:  # pragma: no cover - expand() makes only the stages above
        raise InputError(f"unknown sweep stage {task.stage!r}")
    return Outcome(task.key, "done", {"": result.artifact.ref}, reused=result.reused)


def row_units(tasks: list[Task], spec: SweepSpec, capacity: int | None = None) -> list[list[Task]]:
    """``tasks`` as the units a sweep submits: the train cells of one env whose method takes env
    steps together as rows (each seed of each cell a member; rows split at ``capacity``
    members, default :func:`~vpil_data.stages.train.row_capacity`), every other task alone."""
    capacity = capacity or row_capacity(spec.ppo_config().n_envs)
    units: list[list[Task]] = []
    open_rows: dict[str, list[Task]] = {}
    for task in tasks:
        if task.stage != "train" or not registry.get(task.method).takes_env_steps:
            units.append([task])
            continue
        row = open_rows.get(task.env_id)
        if row is None or sum(len(t.seeds) for t in row) + len(task.seeds) > capacity:
            row = open_rows[task.env_id] = []
            units.append(row)
        row.append(task)
    return units


def execute_row(tasks: list[Task], spec: SweepSpec, store: Store, parents: list[str]) -> list[Outcome]:
    """Run train cells as one row (:func:`vpil_data.api.train_together`): each cell's inputs are
    made and checked first, so a cell that cannot start fails alone and the others train."""
    start = time.perf_counter()
    outcomes = {task.key: Outcome(task.key, "done", reused=True) for task in tasks}
    members: list[tuple[Task, int, api.TrainConfig]] = []
    for task, parent in zip(tasks, parents):
        try:
            config = train_config(spec, task, parent)
            prepared = api.prepare_together([dataclasses.replace(config, seed=seed) for seed in task.seeds], store)
        except Exception as error:  # noqa: BLE001 - a failing cell is recorded, the others go on
            outcomes[task.key] = Outcome(task.key, "failed", errors={"": _one_line(error)})
            continue
        members += [(task, seed, c) for seed, c in zip(task.seeds, prepared)]
    try:
        results = api.train_together([c for _, _, c in members], store, continue_saved=True) if members else []
    except Exception as error:  # noqa: BLE001 - the row as a whole failed: each of its cells says why
        results = []
        for task in {task.key: task for task, _, _ in members}.values():
            outcomes[task.key] = Outcome(task.key, "failed", errors={"": _one_line(error)})
    for (task, seed, _), result in zip(members, results):
        outcome = outcomes[task.key]
        if isinstance(result, Diverged):
            outcome.errors[str(seed)] = _one_line(result)
        else:
            outcome.refs[str(seed)] = result.artifact.ref
            outcome.reused = outcome.reused and result.reused
            outcome.env_steps += 0 if result.reused else result.artifact.metrics.env_steps
    for outcome in outcomes.values():
        if outcome.status == "done" and outcome.errors and not outcome.refs:
            outcome.status = "failed"
        outcome.seconds = round(time.perf_counter() - start, 2)
    return [outcomes[task.key] for task in tasks]


def _find_seeds(task: Task, config: api.TrainConfig, store: Store) -> Outcome:
    outcome = Outcome(task.key, "done", reused=True)
    for seed in task.seeds:
        try:
            result, = api.run_seeds(config, [seed], store)
            outcome.refs[str(seed)] = result.artifact.ref
        except NotInStore:
            outcome.status = "missing"
    return outcome


def _one_line(error: BaseException) -> str:
    message = " ".join(str(error).split()) or type(error).__name__
    if not isinstance(error, (InputError, Diverged)):
        where = traceback.extract_tb(error.__traceback__)[-1:] if error.__traceback__ else []
        place = f" (at {where[0].filename.rsplit('/', 1)[-1]}:{where[0].lineno})" if where else ""
        message = f"{type(error).__name__}: {message}{place}"
    return message
