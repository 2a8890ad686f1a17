"""``torchrl-duq sweep``: a grid of training runs, on this machine or on a Ray cluster.

A grid is a YAML (or JSON) file::

    out_dir: results/runs            # root of the run directories
    base:                            # TrainConfig fields shared by every run
      steps: 50000
      eval_interval: 5000
    grid:                            # every combination of these lists
      dataset: [hopper-medium, walker2d-medium]
      algo: [cql, bcq]
      duq: [false, true]
      seed: [0, 1, 2]
    overrides:                       # then, where a run matches, these fields are set
      - match: {dataset: walker2d-medium, algo: cql, duq: true}
        set: {n_clusters: 512}

Each run is one :func:`torchrl_duq.train.train` call in its own process, with
its own share of the CPU threads. Finished runs (a ``result.json`` at the
configured number of steps) are skipped, interrupted ones resume from their
checkpoint (``--dry-run`` lists a run whose evaluation rows came without their
checkpoint as ``restart``: it trains again from step 0 and checks the rows it
re-does against the earlier ones), and one run's failure does not stop the others. A run being
trained by another process (its ``.lock``) is left to it, so two sweeps over
one grid share the work instead of colliding. ``--backend ray``
sends the same runs to a Ray cluster (``ray.init(address=...)``) instead of
local processes: Ray schedules them, nothing here does.
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import multiprocessing as mp
import os
import time
import traceback
from pathlib import Path
from typing import Any, Callable, NamedTuple

from torchrl_duq._argtypes import positive_int
from torchrl_duq.train.config import SEQUENCE_FIELDS, TrainConfig, _resolved, yaml_number

__all__ = ["duration_text", "expand_grid", "expected_seconds", "load_grid", "measured_speeds", "parse_duration", "parse_only",
           "run_standing", "run_sweep", "select", "speed_text"]

_FIELDS = {f.name for f in dataclasses.fields(TrainConfig)}


def _unique_key_loader():
    # PyYAML keeps the last of a key given twice (seed: [0] ... seed: [1]) without a word
    import yaml

    class UniqueKeyLoader(yaml.SafeLoader):
        def construct_mapping(self, node, deep=False):
            seen = set()
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=deep)
                if key in seen:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"{key!r} is given twice in one mapping: keep one", key_node.start_mark)
                seen.add(key)
            return super().construct_mapping(node, deep=deep)

    return UniqueKeyLoader


def load_grid(path: str | Path) -> dict:
    r"""Reads a grid file (YAML, or JSON by its ``.json`` suffix).

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "grid.yaml"
        >>> _ = path.write_text("grid:\n  algo: [cql, bcq]\n  seed: [0, 1]\n")
        >>> load_grid(path)
        {'grid': {'algo': ['cql', 'bcq'], 'seed': [0, 1]}}
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"No grid file at {path}.")
    text = path.read_text()
    if path.suffix == ".json":
        def unique(pairs):
            keys = [k for k, _ in pairs]
            twice = sorted({k for k in keys if keys.count(k) > 1})
            if twice:
                raise ValueError(f"{path} gives {twice} twice in one object: keep one of each.")
            return dict(pairs)

        try:
            spec = json.loads(text, object_pairs_hook=unique)
        except json.JSONDecodeError as err:
            raise ValueError(f"{path} is not valid JSON ({err}).") from None
    else:
        import yaml

        try:
            spec = yaml.load(text, Loader=_unique_key_loader())  # noqa: S506 (a SafeLoader)
        except yaml.YAMLError as err:
            raise ValueError(f"{path} is not valid YAML ({err}).") from None
    if not isinstance(spec, dict):
        raise ValueError(
            f"{path} holds {'nothing' if spec is None else type(spec).__name__ + ' ' + repr(spec)[:60]}; a grid file "
            "is a mapping of out_dir, base, grid and overrides, e.g. 'grid: {algo: [cql, bcq], seed: [0, 1]}'."
        )
    return spec


def _check_fields(fields, where: str) -> None:
    unknown = sorted(set(fields) - _FIELDS)
    if unknown:
        raise ValueError(
            f"Unknown TrainConfig field(s) {unknown} in {where}; known fields: {sorted(_FIELDS)}."
        )


def expand_grid(spec: dict) -> list[TrainConfig]:
    """The validated :class:`TrainConfig` of every run of a grid, in grid order.

    Raises before anything runs if a field is unknown, a value is invalid, or
    two different runs would share a run directory. Each of ``overrides``' rules
    matches the grid point as written (its base and grid values, with the fields the
    algorithm fills in, e.g. ``state_norm``, read as it reads them), not what an earlier
    rule set; a rule that matches no run, or whose ``set`` makes two grid points one
    run, is refused.

    Examples:
        >>> runs = expand_grid({
        ...     "base": {"steps": 1000},
        ...     "grid": {"algo": ["cql", "bcq"], "duq": [False, True]},
        ...     "overrides": [{"match": {"algo": "bcq", "duq": True}, "set": {"n_clusters": 2048}}],
        ... })
        >>> [(c.algo, c.duq, c.n_clusters) for c in runs]
        [('cql', False, 1024), ('cql', True, 1024), ('bcq', False, 1024), ('bcq', True, 2048)]
    """
    unknown_top = sorted(set(spec) - {"out_dir", "base", "grid", "overrides"})
    if unknown_top:
        raise ValueError(f"Unknown grid section(s) {unknown_top}; use out_dir, base, grid and overrides.")
    for name, example in (("base", "{steps: 50000}"), ("grid", "{seed: [0, 1, 2]}")):
        if not isinstance(spec.get(name) or {}, dict):
            raise ValueError(f"The grid's {name} must be a mapping of TrainConfig fields, e.g. {name}: {example}; "
                             f"got {spec[name]!r}.")
    if not isinstance(spec.get("overrides") or [], list):
        raise ValueError("The grid's overrides must be a list of {match: {...}, set: {...}} rules, e.g. "
                         f"overrides: [{{match: {{algo: bcq}}, set: {{n_clusters: 2048}}}}]; got {spec['overrides']!r}.")
    base = dict(spec.get("base") or {})
    grid = dict(spec.get("grid") or {})
    overrides = list(spec.get("overrides") or [])
    _check_fields(base, "base")
    _check_fields(grid, "grid")
    for i, rule in enumerate(overrides):
        if not isinstance(rule, dict) or set(rule) != {"match", "set"}:
            got = sorted(rule) if isinstance(rule, dict) else repr(rule)
            raise ValueError(f"overrides[{i}] must have exactly the keys 'match' and 'set', got {got}.")
        for part in ("match", "set"):
            if not isinstance(rule[part], dict):
                raise ValueError(f"overrides[{i}].{part} must be a mapping of TrainConfig fields, got {rule[part]!r}.")
        _check_fields(rule["match"], f"overrides[{i}].match")
        _check_fields(rule["set"], f"overrides[{i}].set")
    if "out_dir" in spec:
        if "out_dir" in base and base["out_dir"] != spec["out_dir"]:
            raise ValueError(f"The grid gives out_dir twice, {spec['out_dir']!r} at the top and {base['out_dir']!r} in "
                             "base: keep one.")
        base["out_dir"] = spec["out_dir"]
    for name, values in grid.items():
        if not isinstance(values, list) or not values:
            raise ValueError(f"grid.{name} must be a non-empty list, got {values!r}.")
        if name in SEQUENCE_FIELDS and not all(isinstance(v, (list, tuple)) for v in values):
            example = "[[-10, 25], [-25, 10]]" if name == "sigmoid_range" else "[[256, 256], [512, 512]]"
            alone = (f"write [{values!r}] to try {values!r} alone, or " if not any(isinstance(v, (list, tuple)) for v in values)
                     else "write each as a list, e.g. ")
            raise ValueError(
                f"grid.{name} is a list of the values the grid tries, and one value of {name} is itself a "
                f"list: {alone}{example} for two; got {values!r}."
            )
    configs, seen, matched = [], {}, set()
    for combo in itertools.product(*grid.values()):
        fields = {**base, **dict(zip(grid, combo))}
        # each rule matches the grid point as written (not what an earlier rule set), validated, so
        # derived fields (env from the dataset) match too
        point = dict(zip(grid, combo))
        written = _validated(fields, point)
        applied = [i for i, rule in enumerate(overrides) if _matches(written.to_dict(), rule["match"])]
        for i in applied:
            fields.update(overrides[i]["set"])
        matched.update(applied)
        cfg = _validated(fields, point, applied)
        run_dir = str(cfg.run_dir())
        if run_dir in seen:
            first, first_written = seen[run_dir]
            if first.differences(cfg.to_dict(), resumable=True):
                raise ValueError(
                    f"Two different runs of the grid share the run directory {run_dir} "
                    f"({_diff(first, cfg)}); give one of them another out_dir."
                )
            # one run where the grid varies a field the run does not read (weight_on of the
            # original reward); but not two runs that an override made one
            made_one = first_written.differences(written.to_dict(), resumable=True)
            if made_one:
                raise ValueError(
                    f"The overrides make two points of the grid ({_diff(first_written, written)}) the same run, "
                    f"{run_dir}: an override's set takes the place of a value the grid varies. Match the rule to "
                    "one of the two points only, or leave that value out of the grid."
                )
            continue
        seen[run_dir] = (cfg, written)
        configs.append(cfg)
    unmatched = [i for i in range(len(overrides)) if i not in matched]
    if unmatched:
        i = unmatched[0]
        raise ValueError(
            f"overrides[{i}] (match {overrides[i]['match']}) matches no run of the grid, so its set "
            f"{overrides[i]['set']} would change nothing: check the rule's values against the grid's "
            "(a typo in a dataset's name?), or drop the rule."
        )
    return configs


def _validated(fields: dict, point: dict, rules: list[int] = ()) -> TrainConfig:
    # a grid point's config; an invalid value's error names the point it came with, and the
    # overrides that set values of it
    try:
        return TrainConfig.from_dict(fields).validate()
    except ValueError as err:
        where = [f"the grid point {point}"] if point else []
        where += [f"overrides[{i}]" for i in rules]
        raise ValueError(f"{err}" + (f" (in {', with '.join(where)})" if where else "")) from None


def _matches(fields: dict, match: dict) -> bool:
    # the values as --only reads them: YAML's 1e-4 is a number, true is not 1; a field left to the
    # algorithm (state_norm: null) matches both as written and as the algorithm reads it
    resolved = _resolved(fields)
    return all(
        _same(fields[k], value) or _same(resolved[k], value)
        for k, value in ((k, _jsonable(yaml_number(v))) for k, v in match.items())
    )


def parse_only(items: list[str]) -> dict[str, list[Any]]:
    """``["algo=sac,bcq", "seed=0"]`` -> ``{"algo": ["sac", "bcq"], "seed": [0]}`` (values read as YAML).

    Examples:
        >>> parse_only(["algo=sac,bcq", "duq=true", "sigmoid_range=[-25, 10]", "actor_lr=1e-4"])
        {'algo': ['sac', 'bcq'], 'duq': [True], 'sigmoid_range': [[-25, 10]], 'actor_lr': [0.0001]}
    """
    import yaml

    selected: dict[str, list[Any]] = {}
    for item in items:
        name, sep, values = item.partition("=")
        if not sep or not values:
            raise ValueError(f"--only takes FIELD=VALUE[,VALUE...], got {item!r} (e.g. --only algo=sac).")
        _check_fields({name: None}, "--only")
        try:
            parsed = yaml.safe_load(f"[{values}]")  # as a YAML list: keeps [-25, 10] whole
        except yaml.YAMLError as err:
            raise ValueError(f"--only {item!r}: cannot read {values!r} as YAML values ({err}).") from None
        selected.setdefault(name, []).extend(yaml_number(v) for v in parsed)
    return selected


def _same(a, b) -> bool:
    # True == 1 in Python; in a config a flag and a number are not the same value
    if isinstance(a, bool) or isinstance(b, bool):
        return type(a) is type(b) and a == b
    return a == b


def select(configs: list[TrainConfig], only: dict[str, list[Any]]) -> list[TrainConfig]:
    """The runs whose (validated) fields take one of the listed values for every field of ``only``.

    Examples:
        >>> runs = expand_grid({"grid": {"algo": ["cql", "sac"], "seed": [0, 1]}})
        >>> [(c.algo, c.seed) for c in select(runs, {"algo": ["sac"]})]
        [('sac', 0), ('sac', 1)]
    """
    _check_fields(only, "--only")

    def keep(cfg: TrainConfig) -> bool:
        fields = cfg.to_dict()
        return all(any(_matches(fields, {k: v}) for v in values) for k, values in only.items())

    return [cfg for cfg in configs if keep(cfg)]


def _jsonable(value):
    return json.loads(json.dumps(value))


def _diff(a: TrainConfig, b: TrainConfig) -> str:
    return ", ".join(f"{k}: {mine!r} vs {theirs!r}" for k, (theirs, mine) in a.differences(b.to_dict(), resumable=True).items())


def _status(cfg: TrainConfig) -> str:
    from torchrl_duq.train import RunFileError

    try:
        return _read_status(cfg)
    except RunFileError:
        return "unreadable"  # run, it fails naming the file and the fix; the rest of the grid goes on


def run_standing(cfg: TrainConfig) -> tuple[str, dict[str, tuple]]:
    """Where the run folder of ``cfg`` stands against ``cfg`` and this code: ``(standing, settings)``.

    - ``"mismatch"``: the folder holds another configuration's run: never this configuration's
      result, whatever it finished;
    - ``"stale"``: it finished under other algorithm settings than this code's, the defaults having
      changed since (``settings``: ``{setting: (recorded, now)}``, empty for the other standings);
      it trains again from step 0 once moved away;
    - ``"finished"``: its result is this configuration's, at its budget;
    - ``"unfinished"``: anything else (nothing yet, in progress, finished at a smaller budget).

    The sweep (what it skips) and the report's grid status (what it counts) both read it.

    Raises:
        RunFileError: a run file that cannot be read.

    Examples:
        >>> import tempfile
        >>> run_standing(TrainConfig(algo="iql", out_dir=tempfile.mkdtemp()))
        ('unfinished', {})
    """
    from torchrl_duq.train import ConfigMismatchError, RunFiles
    from torchrl_duq.train.factories import settings_for
    from torchrl_duq.train.loop import settings_differences

    files = RunFiles(cfg.run_dir())
    saved = files.read_config()
    if saved is not None:
        try:
            cfg.check_same_run(saved, files.dir)
        except ConfigMismatchError:
            return "mismatch", {}
    if files.finished_result(cfg.steps) is None:
        return "unfinished", {}
    if saved is not None and saved.get("loss_settings") is not None:  # (none recorded: nothing to compare)
        differences = settings_differences(saved, settings_for(cfg))
        if differences:
            return "stale", differences
    return "finished", {}


def _read_status(cfg: TrainConfig) -> str:
    from torchrl_duq.train import RunFiles

    standing, _ = run_standing(cfg)
    if standing in ("finished", "mismatch"):
        return standing  # a mismatch is run: it fails with the difference
    if standing == "stale":
        return "mismatch"  # run, it fails naming the settings that changed
    files = RunFiles(cfg.run_dir())
    # what the run will read, read now, so that a damaged file is listed unreadable (RunFileError),
    # not interrupted: its rows, and its checkpoint where that is not an intact zip (torch.save's)
    files.read_evals()
    if files.checkpoint.exists() and not _intact_zip(files.checkpoint):
        files.load_checkpoint()  # (a checkpoint torch still reads is one)
    # a run finished at a smaller budget continues from its checkpoint
    if files.read_result() is not None:
        return "interrupted" if files.checkpoint.exists() else "restart"
    return files.status()


def _intact_zip(path: Path) -> bool:
    # every member's CRC checks (a cut or overwritten torch.save file fails), without unpickling
    import zipfile

    try:
        with zipfile.ZipFile(path) as archive:
            return archive.testzip() is None
    except (OSError, zipfile.BadZipFile):
        return False


def _die_with_parent() -> None:
    # A local worker ends when the sweep that started it dies (killed, or its session ended):
    # an orphan would go on taking runs from a queue nobody reads. Its run resumes from its
    # checkpoint next time. Linux only (prctl PR_SET_PDEATHSIG); elsewhere a no-op.
    import ctypes
    import signal
    import sys

    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        except OSError:
            pass


#: the file a Ray sweep's driver leaves in each out_dir while its tasks run, which a task finds
#: there only where the node shares the driver's disk
_SHARED_MARK = ".torchrl-duq-sweep"


def _run_one(config: dict, threads: int, cwd: str | None = None, mark: str | None = None) -> dict:
    # Runs in a worker process (or a Ray task): one run, its own thread budget. A Ray task runs
    # in its worker's own folder, on another node perhaps: ``cwd``, the driver's, makes the
    # grid's relative paths (out_dir, a dataset file) name the files the driver reads to skip
    # finished runs, with the config, and so the run's identity, as the grid gives it.
    import torch

    from torchrl_duq.train import RunLockedError, train

    cfg = TrainConfig.from_dict({**config, "num_threads": threads, "progress": False})
    try:
        # everything the task does is in here: a Ray task that raises reads as a dead worker
        if cwd is not None:
            try:
                os.chdir(cwd)
            except OSError as err:
                raise FileNotFoundError(
                    f"this node has no {cwd}, the driver's folder ({err}): a Ray cluster's nodes need the "
                    "grid's folder at the same path (a shared filesystem), as its out_dir and datasets are there"
                ) from None
        if mark is not None and not (Path(cfg.out_dir) / mark).exists():
            # the same path on a disk of its own: its runs would be trained again, and written where
            # the driver never reads them
            raise FileNotFoundError(
                f"this node's {Path(cfg.out_dir).resolve()} is not the driver's: the mark the driver left there "
                f"({mark}) is missing. A Ray cluster's nodes need the grid's out_dir on a shared filesystem, "
                "not a copy at the same path"
            )
        torch.set_num_threads(threads)
        result = train(cfg)
        return {"run": str(cfg.run_dir()), "status": "done", "final_score": result["final_score"]}
    except RunLockedError as err:  # another sweep (or a hand-started train) has it
        return {"run": str(cfg.run_dir()), "status": "busy", "error": str(err)}
    except Exception as err:  # one failed run must not stop the grid
        return {"run": str(cfg.run_dir()), "status": "failed", "error": f"{type(err).__name__}: {err}",
                "traceback": traceback.format_exc()}


def _ray_config(cfg: TrainConfig) -> dict:
    """What a Ray task gets of ``cfg``: Ray shows a task only the GPU it assigned it, as
    ``cuda:0``, so a run of ``cuda:N`` trains on ``cuda``, that one (the device is not part of a
    run's identity).

    Examples:
        >>> _ray_config(TrainConfig(device="cuda:1"))["device"], _ray_config(TrainConfig())["device"]
        ('cuda', 'cpu')
    """
    return {**cfg.to_dict(), "device": "cuda" if cfg.device.startswith("cuda") else cfg.device}


def _collect(get, cfg: TrainConfig) -> dict:
    # A Ray task whose worker died loses its run, not the sweep.
    try:
        return get()
    except Exception as err:
        return {"run": str(cfg.run_dir()), "status": "failed", "error": f"worker died: {type(err).__name__}: {err}"}


def _child(conn, target, args, parent: int | None = None) -> None:
    _die_with_parent()
    if parent is not None and os.getppid() != parent:
        # the sweep died while this process was starting (it imports torch before it gets
        # here, seconds in which no death signal was set): no one will read its result
        os._exit(1)
    try:
        result = target(*args)
    except KeyboardInterrupt:  # Ctrl-C reaches every process of the terminal's group: the sweep
        os._exit(130)  # says what it means once, without a traceback from each run's process
    conn.send((result,))  # a 1-tuple: a job may return None
    conn.close()


def _run_processes(jobs: list[tuple[Any, tuple]], parallel: int, admit: Callable[[int], dict | None] | None = None):
    """Runs ``target(*args)`` of each job in a process of its own, ``parallel`` at a time.

    Yields ``(index, result, None)`` as each job returns, or ``(index, None, exitcode)``
    when its process died without a result (killed, out of memory): one process
    per job, so a death costs that job only (a process pool breaks whole), and each
    run starts with a fresh interpreter. ``admit(index)``, asked as a job's turn comes,
    returns ``None`` to start it or a record to yield in its place, unstarted.
    """
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    queue, running = list(enumerate(jobs)), {}
    try:
        while queue or running:
            while queue and len(running) < parallel:
                index, (target, args) = queue.pop(0)
                refused = admit(index) if admit is not None else None
                if refused is not None:
                    yield index, refused, None
                    continue
                receive, send = ctx.Pipe(duplex=False)
                # not daemonic: a run may start processes of its own
                process = ctx.Process(target=_child, args=(send, target, args, os.getpid()))
                process.start()
                send.close()  # the child holds the other end
                running[receive] = (index, process)
            if not running:  # every job left was refused
                continue
            # a pipe turns readable when its job sends its result, or at end of file when the
            # process died: reading it at once also means a large result never blocks its sender
            for receive in wait(list(running)):
                index, process = running.pop(receive)
                try:
                    message = receive.recv()
                except EOFError:  # died without sending
                    message = None
                receive.close()
                process.join()
                yield (index, message[0], None) if message is not None else (index, None, process.exitcode)
    finally:
        # interrupted (Ctrl-C, an error, the caller stopped reading): no run outlives the sweep;
        # each resumes from its checkpoint next time
        for _, process in running.values():
            process.terminate()
            process.join()


#: on top of the updates, what a run's evaluations and start (loading the data, fitting DUQ) cost
EXPECTED_OVERHEAD = 0.1


def _steps_left(cfg: TrainConfig) -> int:
    # from the checkpoint's step, where the run resumes (between evaluations, or before rows a
    # backup's checkpoint lacks); from the last evaluation on record where the checkpoint cannot
    # be read; a restart (rows without checkpoint) starts again from step 0
    import torch

    from torchrl_duq.train import RunFileError, RunFiles

    files = RunFiles(cfg.run_dir())
    if not files.checkpoint.exists():
        return cfg.steps
    try:  # memory-mapped: the step is read without loading the networks' tensors
        return max(0, cfg.steps - int(torch.load(files.checkpoint, map_location="cpu", weights_only=False, mmap=True)["step"]))
    except Exception:  # not a zip checkpoint, or damaged: training will say so; the rows estimate it
        pass
    try:
        rows = files.read_evals()
    except RunFileError:  # the run fails, naming the file; count it whole
        rows = []
    return max(0, cfg.steps - max((row["step"] for row in rows), default=0))


def measured_speeds(configs: list[TrainConfig], threads: int | None = None) -> dict[str, float]:
    """``algo -> median updates/s`` over the evaluation rows of ``configs``' runs trained on the
    kind of device each config now names (rows record it since 2026-12-21; older rows, their
    run's ``config.json``'s first device); of those, the rows timed at ``threads`` torch threads
    per run where there are any (rows record their threads), and of those the rows timed on this
    CPU where there are any (rows recorded their CPU since 2026-12-20). One speed per algorithm: a
    grid whose runs of one algorithm name different devices gets one median of both; sweep them
    apart (``--only``, ``--device``).

    Examples:
        >>> import tempfile
        >>> measured_speeds(expand_grid({"out_dir": tempfile.mkdtemp(), "grid": {"algo": ["cql"]}}))
        {}
    """
    return _median_speeds(_timed_rows(configs), threads)


class _Timed(NamedTuple):
    """One timed evaluation row of a run's ``evals.jsonl``."""

    device: str  #: the kind of device it trained on ("cpu", "cuda")
    cpu: str | None  #: the CPU it was timed on; None in rows written before they recorded it
    threads: int | None  #: its torch threads; None in rows written before they recorded them
    updates_per_s: float


def _median_speeds(rows: dict[str, list[_Timed]], threads: int | None = None) -> dict[str, float]:
    # measured_speeds of _timed_rows' rows: those at `threads` where there are any, and of those
    # this CPU's where there are any
    import statistics

    from torchrl_duq._machine import cpu_model

    here, out = cpu_model(), {}
    for algo, timed in rows.items():
        timed = [row for row in timed if threads is not None and row.threads == threads] or timed
        mine = [row.updates_per_s for row in timed if row.cpu == here]
        out[algo] = statistics.median(mine or [row.updates_per_s for row in timed])
    return out


def _timed_rows(configs: list[TrainConfig]) -> dict[str, list[_Timed]]:
    # algo -> _Timed rows, over the rows of the kind of device each config now names
    import torch

    from torchrl_duq.train import RunFileError, RunFiles

    rows = {}
    for cfg in configs:
        files = RunFiles(cfg.run_dir())
        try:
            evals = files.read_evals()
            saved = (files.read_config() or {}).get("device", "cpu") if evals else "cpu"
        except RunFileError:  # that run fails, naming the file; the others still time the grid
            continue
        device = torch.device(cfg.device).type  # a GPU's speed does not time a CPU run, nor the reverse
        for row in evals:
            if "updates_per_s" in row and torch.device(row.get("device", saved)).type == device:
                rows.setdefault(cfg.algo, []).append(_Timed(device, row.get("cpu"), row.get("threads"), row["updates_per_s"]))
    return rows


def _timed_elsewhere(rows: dict[str, list[_Timed]], algos, threads: int | None = None) -> list[str]:
    """One line per algorithm of ``algos`` whose CPU-trained runs :func:`measured_speeds` times by
    other CPUs' rows only (``rows``: :func:`_timed_rows`'). A processor can be slower than another
    for one algorithm and not for another (its matrix-product kernels differ, and the algorithms'
    products differ in shape), so a time limit judged by other CPUs' rows can start a run that
    does not finish in time."""
    from torchrl_duq._machine import cpu_model

    here, lines = cpu_model(), []
    for algo in sorted(algos):
        timed = [row for row in rows.get(algo, ()) if row.device == "cpu"]
        counts = {row.threads for row in timed}
        if threads is not None and timed and threads not in counts:
            others = ", ".join(sorted(str(n) if n is not None else "threads not recorded" for n in counts))
            lines.append(f"note: {algo} is timed by rows at other torch thread counts ({others}), none at this "
                         f"sweep's {threads} per run; the time limit's estimates for it are rough until a run of "
                         "it at that count records its own rows")
        timed = [row for row in timed if threads is not None and row.threads == threads] or timed
        cpus = [row.cpu for row in timed]
        if cpus and here not in cpus:
            others = ", ".join(sorted({cpu or "CPU not recorded" for cpu in cpus}))
            lines.append(f"note: {algo} is timed by rows of other CPUs ({others}), none of this one ({here}); "
                         "its speed here may differ, so the time limit's estimates for it are rough until a run "
                         "of it here records its own rows")
    return lines


def expected_seconds(cfg: TrainConfig, speeds: dict[str, float]) -> float | None:
    """The seconds ``cfg``'s run should still take: its steps left at its algorithm's speed, plus
    :data:`EXPECTED_OVERHEAD` for evaluations and start-up; ``None`` with no speed measured.

    Examples:
        >>> import tempfile
        >>> cfg = TrainConfig(algo="cql", steps=50_000, out_dir=tempfile.mkdtemp()).validate()
        >>> round(expected_seconds(cfg, {"cql": 6.0}) / 3600, 2)  # not started: 50k steps at 6 updates/s
        2.55
        >>> expected_seconds(cfg, {"sac": 80.0}) is None
        True
    """
    speed = speeds.get(cfg.algo)
    if not speed:
        return None
    return _steps_left(cfg) / speed * (1.0 + EXPECTED_OVERHEAD)


def _cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def run_sweep(
    configs: list[TrainConfig],
    *,
    backend: str = "local",
    parallel: int | None = None,
    threads: int | None = None,
    ray_address: str | None = None,
    progress: bool = True,
    time_limit: float | None = None,
    speeds: dict[str, float] | None = None,
    statuses: list[str] | None = None,
) -> list[dict]:
    """Runs every config not yet finished; returns one record per run, in the order of ``configs``
    (whichever order the runs finished in).

    Args:
        configs (list of TrainConfig): from :func:`expand_grid`.

    Keyword Args:
        backend (str): ``"local"`` (worker processes) or ``"ray"``. Default: ``"local"``.
        parallel (int, optional): local runs side by side; default: the CPU count, divided
            by ``threads`` when that is given, and 1 when a run trains on a GPU (its runs all
            name the same device).
        threads (int, optional): torch threads per run; default: CPU count // parallel
            (locally), 1 (Ray, which reserves that many CPUs per task).
        ray_address (str, optional): an existing Ray cluster; default: a local one.
        progress (bool): a progress bar over runs. Default: ``True``.
        time_limit (float, optional): seconds from now (local backend): a run starts only if
            it is expected to finish within them (:func:`expected_seconds`); the others are
            left for next time, and shorter runs later in the grid may start in their place.
            An algorithm no run has timed yet starts while time is left, and its first runs'
            speed then judges the rest.
            A run already started is not stopped. Default: no limit.
        speeds (dict, optional): ``algo -> updates/s`` for that estimate; default:
            :func:`measured_speeds` of ``configs``.
        statuses (list of str, optional): each config's status as the caller has just read it
            (one per config, in their order), so that the run files are not read twice; a run
            listed unfinished that has finished since returns its result from its worker. Default: read here.

    Returns:
        a list of dicts with ``run``, ``status`` (``"skipped"``, ``"done"``,
        ``"busy"``: another process is training it, ``"deferred"``: not started, to fit
        ``time_limit``, or ``"failed"``) and ``final_score`` or ``error``.

    Examples:
        >>> import tempfile
        >>> configs = expand_grid({"out_dir": tempfile.mkdtemp(), "grid": {"algo": ["cql"]}})
        >>> run_sweep([], progress=False)  # nothing to run
        []
        >>> [(c.algo, c.duq, c.seed) for c in configs]  # one setting, on TrainConfig's defaults
        [('cql', False, 0)]
        >>> run_sweep(configs, parallel=2)  # trains the grid; see tests/test_sweep.py  # doctest: +SKIP
    """
    import warnings

    from tqdm.auto import tqdm

    # what the arguments get wrong, before any run file is read
    if backend not in ("local", "ray"):
        raise ValueError(f"Unknown sweep backend {backend!r}: use 'local' or 'ray'.")
    if time_limit is not None and backend != "local":
        raise ValueError("time_limit (--time-limit) schedules local runs; on Ray, use the cluster's own job time limits.")
    if backend == "ray" and parallel is not None:
        warnings.warn("parallel (--parallel) sets the local backend's runs side by side; Ray places its tasks by "
                      "the CPUs (threads) and GPUs each asks for, so it is not used.", UserWarning, stacklevel=2)
    if statuses is None:
        statuses = [_status(c) for c in configs]
    elif len(statuses) != len(configs):
        raise ValueError(f"statuses has {len(statuses)} entries for {len(configs)} configs: give one per config, "
                         "in their order, or none (they are read here).")
    finished = [status == "finished" for status in statuses]
    records = [{"run": str(c.run_dir()), "status": "skipped"} for c, done in zip(configs, finished) if done]
    todo = [c for c, done in zip(configs, finished) if not done]
    # the cores this process may use (a container's or taskset's share), not the machine's
    cores = _cores()
    if backend == "local" and parallel is None and any(c.device.startswith("cuda") for c in todo):
        parallel = 1  # not one run per core on one GPU; --parallel says how many share it
    if backend == "local":
        # threads given alone: as many runs side by side as their threads fit in the cores. Each
        # run's share is of the runs asked for side by side, not of those left: a lone run resumed
        # by `--parallel 2` trained at 2 threads, against its earlier rows' 1 (other numbers, and
        # the time limit's estimate judged it by 1-thread rows)
        asked = parallel or max(1, cores // (threads or 1))
        threads = threads or max(1, cores // asked)
        parallel = max(1, min(asked, len(todo) or 1))
        if parallel * threads > cores:
            warnings.warn(f"{parallel} runs side by side at {threads} torch threads each take {parallel * threads} "
                          f"threads on {cores} cores: they slow each other, and their timed rows with them. "
                          f"Give --parallel and --threads whose product is at most {cores}.", UserWarning, stacklevel=2)
    bar = tqdm(total=len(configs), initial=len(records), disable=not progress, desc="sweep", unit="run")
    if backend == "local":
        jobs = [(_run_one, (c.to_dict(), threads)) for c in todo]
        admit = None
        if time_limit is not None:
            deadline = time.monotonic() + time_limit
            known = dict(speeds if speeds is not None else measured_speeds(configs, threads))

            def admit(index: int) -> dict | None:
                cfg, left = todo[index], deadline - time.monotonic()
                if cfg.algo not in known:  # timed by now, perhaps, by this sweep's first runs of it
                    known.update({a: v for a, v in measured_speeds(configs, threads).items() if a not in known})
                need = expected_seconds(cfg, known)
                if need is None:  # no speed to judge by: it starts while there is time left
                    if left > 0:
                        return None
                    return {"run": str(cfg.run_dir()), "status": "deferred",
                            "error": f"no {cfg.algo} speed measured yet, and the time limit is spent"}
                if need <= left:
                    return None
                return {"run": str(cfg.run_dir()), "status": "deferred",
                        "error": f"expected to need {duration_text(need)} ({_steps_left(cfg):,} steps at "
                                 f"{speed_text(known[cfg.algo])} updates/s), {duration_text(left)} of the time limit left"}

        for index, record, exitcode in _run_processes(jobs, parallel, admit):
            if record is None:
                record = {"run": str(todo[index].run_dir()), "status": "failed",
                          "error": f"worker died (exit code {exitcode}); the run resumes from its checkpoint next time"}
            records.append(record)
            bar.update(1)
    else:  # ray
        try:
            import ray
        except ImportError:
            raise ImportError("backend='ray' needs Ray: pip install 'torchrl_duq[ray]'.") from None
        if not ray.is_initialized():
            # the workers' output reaches the driver, as the local backend's does: a run's
            # warnings (a restart that did not reproduce its rows, other data) are the user's to see
            ray.init(address=ray_address, include_dashboard=False, log_to_driver=True)
        threads = threads or 1

        # a GPU run asks Ray for a GPU, so that Ray places it on a node that has one
        remote = {gpus: ray.remote(num_cpus=threads, num_gpus=gpus)(_run_one) for gpus in (0, 1)}
        mark = f"{_SHARED_MARK}-{os.getpid()}-{time.time_ns()}"  # this sweep's own, beside another's
        marks = {Path(c.out_dir) / mark for c in todo}
        try:
            for path in marks:
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(f"a Ray sweep's mark, while it runs (pid {os.getpid()})\n")
            pending = {remote[int(c.device.startswith("cuda"))].remote(_ray_config(c), threads, os.getcwd(), mark): c
                       for c in todo}
            while pending:
                (done,), _ = ray.wait(list(pending), num_returns=1)
                records.append(_collect(lambda: ray.get(done), pending.pop(done)))
                bar.update(1)
        finally:
            for path in marks:
                path.unlink(missing_ok=True)
    bar.close()
    order = {str(c.run_dir()): i for i, c in enumerate(configs)}
    return sorted(records, key=lambda record: order.get(record["run"], len(order)))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("grid", help="grid file (YAML or JSON)")
    parser.add_argument(
        "--backend", choices=("local", "ray"), default="local",
        help="local: processes on this machine (default); ray: tasks on a Ray cluster",
    )
    parser.add_argument("--parallel", type=positive_int, default=None,
                        help="local runs side by side (default: CPU count, / --threads when given; 1 for GPU runs)")
    parser.add_argument("--threads", type=positive_int, default=None, help="torch threads per run (default: CPU count / --parallel locally, 1 on Ray)")
    parser.add_argument("--ray-address", default=None, help="an existing Ray cluster's head, HOST:PORT (default: "
                        "Ray's own: $RAY_ADDRESS, else a cluster started on this machine, else a new local one)")
    parser.add_argument("--dry-run", action="store_true", help="list the runs and their status, run nothing")
    parser.add_argument(
        "--only", action="append", default=[], metavar="FIELD=VALUE[,VALUE]",
        help="run only the grid's runs with these values (repeatable; e.g. --only algo=cql on a GPU machine)",
    )
    parser.add_argument(
        "--time-limit", default=None, type=_duration_argument, metavar="DURATION",
        help="start a run only if it should finish within this time from now, e.g. 2h30m, 150m, 9000s "
        "(its steps left at its algorithm's measured speed on this CPU, plus 10%%); the others wait for "
        "next time and shorter ones may start instead (local backend; default: no limit)",
    )
    parser.add_argument(
        "--device", default=None,
        help="train every selected run on this device (e.g. cuda), over the grid's; a run's device is not "
        "part of its identity, so a CPU-started run resumes on the GPU",
    )


def duration_text(seconds: float) -> str:
    """A time as the sweep's messages give it: hours to 0.1 from one hour, else minutes or seconds.

    Examples:
        >>> [duration_text(s) for s in (7560.0, 3600.0, 740.0, 22.4, -3.0)]
        ['2.1 h', '1.0 h', '12 min', '22 s', '0 s']
    """
    seconds = max(seconds, 0.0)
    if seconds >= 3600:
        return f"{seconds / 3600:.1f} h"
    if seconds >= 60:
        return f"{seconds / 60:.0f} min"
    return f"{seconds:.0f} s"


def speed_text(updates_per_s: float) -> str:
    """A speed to the digits a time computed from it needs: 4.69, not 4.7, below 10 updates/s.

    Examples:
        >>> [speed_text(v) for v in (4.694, 0.051, 12.34)]
        ['4.69', '0.05', '12.3']
    """
    return f"{updates_per_s:.2f}" if updates_per_s < 10 else f"{updates_per_s:.1f}"


def parse_duration(text: str) -> float:
    """Seconds in ``"2h30m"``, ``"150m"``, ``"1.5h"``, ``"90s"`` or plain seconds (``"5400"``).

    Examples:
        >>> parse_duration("2h30m"), parse_duration("1.5h"), parse_duration("90s"), parse_duration("600")
        (9000.0, 5400.0, 90.0, 600.0)
    """
    import re

    text = str(text).strip().lower()
    parts = re.fullmatch(r"(?:(\d+(?:\.\d+)?)h)?(?:(\d+(?:\.\d+)?)m)?(?:(\d+(?:\.\d+)?)s?)?", text)
    if not text or parts is None or not any(parts.groups()):
        raise ValueError(f"Not a duration: {text!r}; write e.g. 2h30m, 150m, 1.5h, 90s or 5400 (seconds).")
    hours, minutes, seconds = (float(g) if g else 0.0 for g in parts.groups())
    return hours * 3600 + minutes * 60 + seconds


def _duration_argument(text: str) -> float:
    try:
        return parse_duration(text)
    except ValueError as err:  # argparse shows this message, not a generic one
        raise argparse.ArgumentTypeError(str(err)) from None


def run(args: argparse.Namespace) -> int:
    grid = expand_grid(load_grid(args.grid))
    only = parse_only(args.only)
    for name, values in only.items():
        # a value no run of the grid takes is a typo, which the others' matches would hide
        # (--only algo=sac,sacc ran sac alone, without a word)
        missing = [value for value in values if not select(grid, {name: [value]})]
        if missing:
            # as the runs train: a learning rate left to the algorithm (null) is its paper's
            taken = sorted({json.dumps(_jsonable(_resolved(cfg.to_dict())[name])) for cfg in grid})
            raise ValueError(f"--only {name}: no run of {args.grid} has {name} "
                             f"{' or '.join(map(repr, missing))}; its runs' values: {', '.join(taken)}.")
    configs = select(grid, only)
    if getattr(args, "device", None):
        configs = [dataclasses.replace(cfg, device=args.device).validate() for cfg in configs]
    if not configs:
        raise ValueError(f"No run of {args.grid} matches --only {' '.join(args.only)}; see --dry-run for the grid's runs.")
    time_limit = getattr(args, "time_limit", None)
    # the whole grid's rows, whatever --only selects, on the device the runs will train on
    timed = [dataclasses.replace(cfg, device=args.device) for cfg in grid] if getattr(args, "device", None) else grid
    rows = _timed_rows(timed)  # the run files are read once, for the speeds and the notes
    # the torch threads each local run will take, where the command says (--threads, or the cores
    # shared by --parallel)
    threads = args.threads or (max(1, _cores() // args.parallel) if args.parallel else None)
    threads = threads if args.backend == "local" else args.threads
    speeds = _median_speeds(rows, threads)
    statuses = [_status(cfg) for cfg in configs]  # read once: for the listing, the device check and the sweep
    if args.dry_run or time_limit is not None:  # the notes are about the time estimates
        unfinished = {cfg.algo for cfg, status in zip(configs, statuses) if status != "finished"}
        for line in _timed_elsewhere(rows, unfinished, threads):
            print(line)
    if args.dry_run:
        from torchrl_duq.train.loop import lock_holder

        for cfg, status in zip(configs, statuses):
            need = expected_seconds(cfg, speeds) if status not in ("finished", "mismatch", "unreadable") else None
            holder = lock_holder(cfg.run_dir()) if status != "finished" else None
            line = f"{'running' if holder else status:12s} {cfg.run_dir()}" + (f"  ~{duration_text(need)}" if need is not None else "")
            print(line + (f"  (being trained by pid {holder['pid']})" if holder else ""))
        print(f"{len(configs)} runs")
        return 0
    if args.backend == "local":  # (Ray's nodes may have the GPUs this machine lacks)
        from torchrl_duq.train.config import check_device_available, check_logger_available

        # once, not in a worker per run: a CUDA grid on a CPU machine failed every one of its runs
        left = [cfg for cfg, status in zip(configs, statuses) if status != "finished"]
        for device in sorted({cfg.device for cfg in left}):
            check_device_available(device)
        for logger in sorted({cfg.logger for cfg in left}):
            check_logger_available(logger)
    records = run_sweep(
        configs, backend=args.backend, parallel=args.parallel, threads=args.threads, ray_address=args.ray_address,
        time_limit=time_limit, speeds=speeds, statuses=statuses,
    )
    failed = [r for r in records if r["status"] == "failed"]
    counts = {s: sum(r["status"] == s for r in records) for s in ("done", "skipped", "busy", "deferred", "failed")}
    print(
        f"{counts['done']} done, {counts['skipped']} already finished, "
        f"{counts['busy']} being trained by another process, {counts['failed']} failed"
        + (f", {counts['deferred']} left for next time (--time-limit)" if time_limit is not None else "")
    )
    for r in records:
        if r["status"] == "deferred":
            print(f"deferred {r['run']}: {r['error']}")
    show = bool(os.environ.get("TORCHRL_DUQ_TRACEBACK"))
    for r in failed:
        print(f"FAILED {r['run']}: {r['error']}")
        if show and r.get("traceback"):
            print(r["traceback"].rstrip())
    if failed and not show and any(r.get("traceback") for r in failed):
        print("(TORCHRL_DUQ_TRACEBACK=1 shows each failed run's traceback)")
    return 1 if failed else 0
