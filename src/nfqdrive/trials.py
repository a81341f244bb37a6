"""Trials over seeds and settings on local processes or a Ray cluster, into one results table.

A trial is a function (named ``module:function``, so any worker can import it) called as
``function(settings, seed) -> dict`` of figures; its ``files`` entry, if any (file name ->
bytes: the learned controller), is kept on disk rather than in the table (:data:`FILES`).
:func:`run_trials` runs every trial of a grid that the results table does not already hold as
finished, on ``local`` worker processes or on Ray (started locally by ``ray.init()`` when no
address is given, or joining a cluster at ``address``), and writes ``results.parquet`` after
every trial: one row per trial with its experiment, seed, every swept field, status (``ok`` or
``error`` with the error's text) and wall time, then the trial's figures. A failing trial is
recorded, not fatal, and is run again next time; a finished one never is -- unless the defaults
its settings override have changed since (a trial carries their :func:`fingerprint`; the old row
stays in the table). Each row also records the :func:`code_version` that measured it: a finished
row measured by other code is kept and reported (:func:`stale`), or measured again with
``rerun_stale`` (the row it replaces goes to ``superseded.parquet``). Sweeps may share a folder,
at once too: each merges its rows into the table on disk under the folder's lock file, so none
is lost.
"""

from __future__ import annotations

import hashlib
import importlib
import itertools
import json
import os
import tempfile
import textwrap
import time
import traceback
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cache
from multiprocessing import get_context
from pathlib import Path
from typing import Any

#: The results table's name in the output directory.
RESULTS = "results.parquet"
#: Where rows replaced by a rerun under other code are kept, in the output directory.
SUPERSEDED = "superseded.parquet"
#: The lock file a sweep holds while it rewrites its folder's tables (two sweeps may share one).
LOCK = ".lock"
#: A trial's figure that holds files (name -> bytes) to keep rather than a figure: the sweep
#: writes them into the row's :func:`trial_folder` under the output directory, before the row
#: that names them (its ``files`` column, JSON, paths relative to the output directory).
FILES = "files"
#: The folder under the output directory that holds the trials' files.
TRIAL_FILES = "trials"
BACKENDS = ("local", "ray")


@dataclass(frozen=True)
class Trial:
    """One run: an experiment's trial function at one seed with some settings.

    Attributes:
        experiment: Label of the experiment (``motor``, ``robot``).
        function: The trial function, ``module:function``.
        seed: The seed (an int >= 0).
        settings: Field -> value overrides (JSON-able; ``a.b`` keys nest).
        defaults: :func:`fingerprint` of the defaults ``settings`` override (the experiment's
            default configuration), so a trial finished under other defaults is not this one.
    """

    experiment: str
    function: str
    seed: int
    settings: dict[str, Any] = field(default_factory=dict)
    defaults: str = ""

    @property
    def key(self) -> str:
        """A stable identity of the trial (finished trials are found by it)."""
        return json.dumps([self.experiment, self.seed, self.settings, self.defaults],
                          sort_keys=True)


def fingerprint(defaults: dict[str, Any]) -> str:
    """A short, stable hash of a JSON-able configuration (12 hex digits)."""
    text = json.dumps(defaults, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


@cache
def code_version() -> str:
    """A short hash (12 hex digits) of this nfqdrive package's Python source, as installed in
    this process: two rows with the same one were measured by the same code."""
    root = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()[:12]


def stale(trials: list[Trial], out_dir: Path, code: str | None = None) -> list[dict[str, Any]]:
    """The finished rows of ``trials`` in ``out_dir``'s table that other code than ``code``
    (default: :func:`code_version`) measured; a row from before versions were recorded counts
    as other code."""
    return _stale({row["key"]: row for row in read_results(out_dir)}, trials,
                  code or code_version())


def _stale(rows: dict[str, dict[str, Any]], trials: list[Trial], code: str
           ) -> list[dict[str, Any]]:
    return [rows[t.key] for t in trials if rows.get(t.key, {}).get("status") == "ok"
            and rows[t.key].get("code") != code]


def parse_seeds(text: str) -> range:
    """``A:B`` (seeds A..B-1) or ``N`` (0..N-1)."""
    try:
        if ":" in text:
            low, high = (int(v) for v in text.split(":"))
        else:
            low, high = 0, int(text)
    except ValueError:
        raise ValueError(f"seeds must be A:B or N (integers), got {text!r}") from None
    if not 0 <= low < high:
        raise ValueError(f"seeds {text!r}: need 0 <= A < B")
    return range(low, high)


def parse_value(text: str) -> Any:
    """A setting's value: JSON where it parses (numbers, true/false, lists), else the text."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_values(text: str) -> list[Any]:
    """A ``--grid`` value list: ``v1,v2,...`` split at the commas outside brackets, braces and
    quotes (so ``[20,20],[30,30]`` is two lists), each read by :func:`parse_value`."""
    items, depth, quote, start = [], 0, "", 0
    for i, char in enumerate(text):
        if quote:
            quote = "" if char == quote and text[i - 1] != "\\" else quote
        elif char in "\"'":
            quote = char
        elif char in "[{":
            depth += 1
        elif char in "]}":
            depth -= 1
        elif char == "," and depth == 0:
            items.append(text[start:i])
            start = i + 1
    items.append(text[start:])
    if depth != 0 or quote:
        raise ValueError(f"unbalanced brackets or quotes in {text!r}")
    return [parse_value(item.strip()) for item in items]


def parse_assignment(text: str, option: str) -> tuple[str, str]:
    """``field=value`` (a ``--set`` or ``--grid`` argument)."""
    name, sep, value = text.partition("=")
    if not sep or not name.strip() or not value.strip():
        raise ValueError(f"{option} takes field=value, got {text!r}")
    return name.strip(), value.strip()


def grid(experiment: str, function: str, seeds: range, fixed: dict[str, Any],
         varied: dict[str, list[Any]], defaults: str = "") -> list[Trial]:
    """Every combination of the ``varied`` values, with ``fixed``, at every seed (over the
    defaults of fingerprint ``defaults``)."""
    names = list(varied)
    trials = []
    for combination in itertools.product(*(varied[n] for n in names)):
        settings = {**fixed, **dict(zip(names, combination, strict=True))}
        trials += [Trial(experiment, function, seed, settings, defaults) for seed in seeds]
    return trials


def nested(settings: dict[str, Any]) -> dict[str, Any]:
    """``{"nfq.epochs": 200}`` as ``{"nfq": {"epochs": 200}}``."""
    out: dict[str, Any] = {}
    for name, value in settings.items():
        *parents, last = name.split(".")
        node = out
        for parent in parents:
            node = node.setdefault(parent, {})
        node[last] = value
    return out


def resolve(path: str) -> Any:
    """The object a ``module:name`` path names (its module imported)."""
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


def run_one(trial: Trial) -> dict[str, Any]:
    """Run one trial in this process; its row (errors are caught and recorded)."""
    start = time.perf_counter()
    row: dict[str, Any] = {"experiment": trial.experiment, "seed": trial.seed,
                           "key": trial.key, "defaults": trial.defaults,
                           "code": code_version(),
                           **{f"set.{k}": json.dumps(v)
                              for k, v in sorted(trial.settings.items())}}
    try:
        function: Callable = resolve(trial.function)
        figures = function(nested(trial.settings), trial.seed)
        _check_files(figures.get(FILES, {}))
        row.update(status="ok", error="", **figures)
    except Exception as exc:  # recorded in the table, the sweep goes on
        row.update(status="error", error=f"{type(exc).__name__}: {exc}",
                   traceback=traceback.format_exc(limit=5))
    row["wall_seconds"] = time.perf_counter() - start
    return row


def _check_files(files: Any) -> None:
    if not isinstance(files, dict):
        raise TypeError(f"a trial's {FILES!r} must map file names to bytes, got {type(files)}")
    for name, content in files.items():
        if not isinstance(name, str) or not name or Path(name).name != name or name[0] == ".":
            raise ValueError(f"a trial's file name must be a plain file name, got {name!r}")
        if not isinstance(content, bytes):
            raise TypeError(f"a trial's file {name!r} must be bytes, got {type(content)}")


def controller_files(controller: Any) -> dict[str, bytes]:
    """A trial's :data:`FILES` entry for its learned controller: ``controller.npz``, the bytes
    its ``save(path)`` writes (through a temporary folder)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "controller.npz"
        controller.save(path)
        return {path.name: path.read_bytes()}


def trial_folder(row: dict[str, Any]) -> str:
    """Where a row's files are kept, relative to the output directory: one folder per trial
    and code version (``seed<S>-<hash of the trial's key>-<code version>``), so a rerun under
    other code keeps the files of the row it supersedes."""
    digest = hashlib.sha256(row["key"].encode()).hexdigest()[:16]
    return f"{TRIAL_FILES}/seed{row['seed']}-{digest}-{row['code']}"


def _keep_files(out_dir: Path, row: dict[str, Any]) -> None:
    """Write the row's files (popped from it) and name them in its ``files`` column."""
    files = row.pop(FILES, None)
    if not files:
        return
    from nfqdrive.data import atomic_write_bytes  # lazily, as pyarrow is: data imports it

    folder = trial_folder(row)
    (out_dir / folder).mkdir(parents=True, exist_ok=True)
    for name, content in files.items():
        atomic_write_bytes(out_dir / folder / name, content, fsync=False)
    row[FILES] = json.dumps(sorted(f"{folder}/{name}" for name in files))


def read_results(out_dir: Path, name: str = RESULTS) -> list[dict[str, Any]]:
    """The rows of ``out_dir/name`` (none if it does not exist)."""
    path = Path(out_dir) / name
    if not path.exists():
        return []
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()


def write_results(out_dir: Path, rows: list[dict[str, Any]], name: str = RESULTS) -> Path:
    """All rows as ``out_dir/name`` (atomically: a crash leaves the previous table)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(out_dir) / name
    columns = sorted({k for row in rows for k in row}, key=_column_order)
    table = pa.Table.from_pylist([{c: row.get(c) for c in columns} for row in rows])
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)
    return path


def _column_order(name: str) -> tuple[int, str]:
    first = ["experiment", "seed", "status"]
    if name in first:
        return (first.index(name), name)
    last = ("error", "traceback", "key", "defaults", "code")
    return (1 if name.startswith("set.") else 3 if name in last else 2, name)


def run_trials(trials: list[Trial], out_dir: Path, *, backend: str = "local", workers: int = 1,
               address: str | None = None,
               progress: Callable[[dict[str, Any], int, int], None] | None = None,
               rerun_stale: bool = False) -> list[dict[str, Any]]:
    """Run the trials the table lacks as finished (see the module docstring), and with
    ``rerun_stale`` also those other code finished (:func:`stale`); the trials' rows."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = {row["key"]: row for row in read_results(out_dir)}
    again = ({row["key"] for row in _stale(rows, trials, code_version())} if rerun_stale
             else set())
    todo = [t for t in trials if rows.get(t.key, {}).get("status") != "ok" or t.key in again]
    done = 0

    def finished(row: dict[str, Any]) -> None:
        nonlocal done
        _keep_files(out_dir, row)
        with _locked(out_dir):  # another sweep may write this table too: merge, lose none
            if row["key"] in again:  # the replaced measurement is kept, not lost
                superseded = read_results(out_dir, SUPERSEDED) + [rows[row["key"]]]
                write_results(out_dir, superseded, SUPERSEDED)
                again.discard(row["key"])
            rows[row["key"]] = row
            on_disk = {r["key"]: r for r in read_results(out_dir)}
            write_results(out_dir, list({**on_disk, row["key"]: row}.values()))
        done += 1
        if progress is not None:
            progress(row, done, len(todo))

    if backend == "ray":
        _run_ray(todo, finished, address, workers)
    elif workers == 1:
        for trial in todo:
            finished(run_one(trial))
    else:
        # spawn: fresh interpreters (no forked torch or numba state, as a cluster node has)
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                                 initializer=_exit_with_parent,
                                 initargs=(os.getpid(),)) as pool:
            futures = [pool.submit(run_one, trial) for trial in todo]
            for future in as_completed(futures):
                finished(future.result())
    return [rows[t.key] for t in trials if t.key in rows]


def _exit_with_parent(parent: int, every: float = 1.0) -> None:
    """In a local worker: end this process within ``every`` seconds of the sweep's own end.

    A sweep stopped by SIGTERM or SIGKILL cannot stop its pool, and the workers would go on
    running trials no one collects; an orphan is re-parented, which a daemon thread notices.
    """
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(every)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


@contextmanager
def _locked(out_dir: Path) -> Iterator[None]:
    """Hold ``out_dir``'s lock file (an advisory POSIX lock; none where fcntl is missing)
    while a sweep reads and rewrites its tables."""
    try:
        import fcntl
    except ImportError:  # not POSIX: one sweep per folder at a time
        yield
        return
    with open(Path(out_dir) / LOCK, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _run_ray(todo: list[Trial], finished: Callable, address: str | None, workers: int) -> None:
    try:
        import ray
    except ImportError:
        raise ImportError("the ray backend needs Ray: pip install 'nfqdrive[ray]'") from None
    started = not ray.is_initialized()
    if started:
        kwargs = {"address": address} if address else {"num_cpus": workers}
        ray.init(include_dashboard=False, log_to_driver=False, **kwargs)
    try:
        remote = ray.remote(num_cpus=1)(run_one)
        pending = [remote.remote(trial) for trial in todo]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            finished(ray.get(ready[0]))
    finally:
        if started:
            ray.shutdown()


def summary_plot(rows: list[dict[str, Any]], path: Path, figure: str = "optimality_ratio"
                 ) -> Path | None:
    """Each finished trial's ``figure`` columns (e.g. ``optimality_ratio.air``) per setting, one
    dot per seed, to ``path`` (PNG); None if no row has such a figure. Each column of dots is
    labelled below the axis (load, then setting), clear of the dots; an optimality ratio's
    plot marks the bound, ratio 1, with a dotted line."""
    from matplotlib.ticker import FuncFormatter

    from nfqdrive.evaluation.figures import pyplot, save

    done = [r for r in rows if r.get("status") == "ok"]
    columns = sorted({k for r in done for k in r if k.startswith(f"{figure}.")})
    if not columns:
        return None
    settings = sorted({_setting(r) for r in done})
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(max(6, 1.8 * len(columns) * len(settings)), 4.5))
    labels = []
    for i, (column, setting) in enumerate(itertools.product(columns, settings)):
        values = [r[column] for r in done if r.get(column) is not None
                  and _setting(r) == setting]
        ax.plot([i] * len(values), values, "o", alpha=0.6)
        wrapped = textwrap.fill(_short(setting), 28, break_long_words=False,
                                break_on_hyphens=False)
        labels.append(f"{column.split('.', 1)[1]}\n{wrapped}")
    if figure == "optimality_ratio":
        ax.axhline(1.0, color="0.5", lw=0.8, ls=":", label="the bound (ratio 1)")
        ax.legend(loc="upper right", fontsize=8)
    ax.set_yscale("log")
    plain = FuncFormatter(lambda value, _: f"{value:g}")
    ax.yaxis.set_major_formatter(plain)
    ax.yaxis.set_minor_formatter(plain)
    ax.set_ylabel(f"{figure} (one dot per seed)")
    ax.set_xticks(range(len(labels)), labels, fontsize=7)
    ax.set_xlim(-0.5, len(labels) - 0.5)
    return save(plt, fig, path)


def _setting(row: dict[str, Any]) -> str:
    return json.dumps({k: v for k, v in row.items() if k.startswith("set.")}, sort_keys=True)


def summary_table(rows: list[dict[str, Any]]) -> list[str]:
    """Markdown lines: per setting and load, the finished seeds' median and worst optimality
    ratio and how many seeds settled every task (a ratio of None, nothing settled, counts as
    worst)."""
    done = [r for r in rows if r.get("status") == "ok"]
    loads = sorted({k.split(".", 1)[1] for r in done for k in r
                    if k.startswith("optimality_ratio.")})
    lines = ["| setting | load | seeds | median ratio | worst ratio | seeds settling every task |",
             "|---|---|---|---|---|---|"]
    for setting in sorted({_setting(r) for r in done}):
        group = [r for r in done if _setting(r) == setting]
        for load in loads:
            if not any(f"optimality_ratio.{load}" in r for r in group):
                continue  # a setting evaluated on other loads (another motor's)
            median, worst, settled = seed_figures(group, load)
            lines.append(f"| {_short(setting)} | {load} | {len(group)} | {median:.2f} | "
                         f"{worst:.2f} | {settled} of {len(group)} |")
    return lines


def seed_figures(group: list[dict[str, Any]], load: str) -> tuple[float, float, int]:
    """Over the rows of one setting: the median and the worst optimality ratio on ``load`` (a
    ratio of None, nothing settled, counts as infinite) and how many seeds settled every task."""
    ordered = sorted(float("inf") if r.get(f"optimality_ratio.{load}") is None
                     else float(r[f"optimality_ratio.{load}"]) for r in group)
    median = (ordered[(len(ordered) - 1) // 2] + ordered[len(ordered) // 2]) / 2
    return median, ordered[-1], sum(r.get(f"settled_fraction.{load}") == 1.0 for r in group)


def _short(setting: str) -> str:
    items = json.loads(setting)
    return ", ".join(f"{k[4:]}={v}" for k, v in items.items()) or "defaults"
