"""Tests for sweeps of trials (nfqdrive.trials) and ``nfqdrive sweep``."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from nfqdrive.cli import app
from nfqdrive.cli.sweep import experiment_defaults
from nfqdrive.experiments.motor import MotorExperimentConfig
from nfqdrive.trials import (
    FILES,
    SUPERSEDED,
    TRIAL_FILES,
    Trial,
    code_version,
    fingerprint,
    grid,
    nested,
    parse_seeds,
    parse_values,
    read_results,
    run_trials,
    stale,
    summary_plot,
    summary_table,
    write_results,
)

MOTOR = "nfqdrive.experiments.motor:trial"
TINY = {"episodes": 2, "relabel_targets": 0, "average_last": 1,
        "nfq.hidden": [4], "nfq.epochs": 3, "eval_loads": ["air"], "eval_tasks": 2}


def figures(rows):
    """What a trial produced, without its wall time."""
    return sorted((r["key"], r["status"], r.get("optimality_ratio.air"), r.get("transitions"))
                  for r in rows)


def test_a_sweep_keeps_each_trials_controller_beside_the_table(tmp_path):
    import json

    from nfqdrive.control.nfq_controller import NFQController
    from nfqdrive.experiments.motor import bench, setup
    from nfqdrive.learning import Recipe

    trial = Trial("motor", MOTOR, 0, TINY)
    row = run_trials([trial], tmp_path)[0]
    assert isinstance(row[FILES], str)  # paths in the table, never bytes
    (path,) = json.loads(read_results(tmp_path)[0][FILES])
    assert path.startswith(f"{TRIAL_FILES}/seed0-") and path.endswith("/controller.npz")
    controller = NFQController.load(tmp_path / path)
    recipe = Recipe().with_overrides(nested({k: v for k, v in TINY.items()
                                             if not k.startswith("eval_")}))
    config = MotorExperimentConfig(recipe=recipe, eval_loads=("air",), eval_tasks=2, seed=0,
                                   curve_seeds=0)
    s = setup(config)
    score, _ = bench(s.eval_loads[0], config, s).score(controller)
    assert score["optimality_ratio"] == row["optimality_ratio.air"]  # the trial's controller
    # a rerun under other code keeps the files of the row it supersedes
    old_path = path.replace(code_version(), "0123456789ab")  # as if older code measured it
    (tmp_path / path).parent.rename((tmp_path / old_path).parent)
    write_results(tmp_path, [{**read_results(tmp_path)[0], "code": "0123456789ab",
                              FILES: json.dumps([old_path])}])
    again = run_trials([trial], tmp_path, rerun_stale=True)[0]
    assert json.loads(again[FILES]) == [path] and (tmp_path / path).exists()
    assert json.loads(read_results(tmp_path, SUPERSEDED)[0][FILES]) == [old_path]
    assert (tmp_path / old_path).exists()


def files_trial(settings, seed):
    """A trial that returns the files ``settings`` names (for the file-name checks)."""
    return {"x": 1.0, FILES: {name: b"data" for name in settings["names"]}}


@pytest.mark.parametrize("name", ["../up.npz", "sub/file.npz", ".hidden", ""])
def test_a_trial_file_with_a_path_in_its_name_is_an_error_row_and_writes_nothing(tmp_path,
                                                                                  name):
    row = run_trials([Trial("t", "test_trials:files_trial", 0, {"names": [name]})],
                     tmp_path)[0]
    assert row["status"] == "error" and "plain file name" in row["error"]
    assert not (tmp_path / TRIAL_FILES).exists() and not (tmp_path.parent / "up.npz").exists()


def test_grids_seeds_and_nested_settings():
    assert list(parse_seeds("3:6")) == [3, 4, 5] and list(parse_seeds("2")) == [0, 1]
    with pytest.raises(ValueError, match="A:B"):
        parse_seeds("x")
    trials = grid("motor", MOTOR, range(2), {"episodes": 4}, {"epsilon": [0.1, 0.3]})
    assert len(trials) == 4 and {t.settings["epsilon"] for t in trials} == {0.1, 0.3}
    assert nested({"nfq.epochs": 5, "episodes": 2}) == {"nfq": {"epochs": 5}, "episodes": 2}


def test_grid_values_split_at_the_commas_outside_lists_objects_and_quotes():
    assert parse_values("1.3,2.0") == [1.3, 2.0]
    assert parse_values("[20,20],[30,30]") == [[20, 20], [30, 30]]  # docs/sweeps.md's example
    assert parse_values('{"a": [1, 2]},"x,y",plain') == [{"a": [1, 2]}, "x,y", "plain"]
    with pytest.raises(ValueError, match="unbalanced"):
        parse_values("[20,20")


def test_a_sweep_writes_one_row_per_trial_records_a_failure_and_resumes(tmp_path):
    trials = [Trial("motor", MOTOR, 0, TINY), Trial("motor", MOTOR, 1, TINY),
              Trial("motor", MOTOR, 0, {**TINY, "episodes": -1})]
    seen = []
    rows = run_trials(trials, tmp_path, progress=lambda row, done, total: seen.append(row))
    assert len(rows) == 3 == len(read_results(tmp_path))
    ok = [r for r in rows if r["status"] == "ok"]
    assert len(ok) == 2 and all(r["optimality_ratio.air"] > 0 for r in ok)
    bad = next(r for r in rows if r["status"] == "error")
    assert "episodes" in bad["error"] and bad["set.episodes"] == "-1"
    seen.clear()
    again = run_trials(trials, tmp_path, progress=lambda row, done, total: seen.append(row))
    assert [r["seed"] for r in seen] == [0]  # only the failed trial runs again
    assert figures(again) == figures(rows)


def test_a_sweep_keeps_the_rows_another_sweep_writes_into_its_folder_meanwhile(tmp_path):
    """Two sweeps into one folder at once: each finished trial merges into the table on disk."""
    other = run_trials([Trial("motor", MOTOR, 5, TINY)], tmp_path / "elsewhere")[0]

    def meanwhile(row, done, total):  # another sweep finishes its trial here
        if done == 1:
            write_results(tmp_path, [*read_results(tmp_path), other])

    run_trials([Trial("motor", MOTOR, 0, TINY), Trial("motor", MOTOR, 1, TINY)], tmp_path,
               progress=meanwhile)
    assert sorted(r["seed"] for r in read_results(tmp_path)) == [0, 1, 5]


def test_a_trial_finished_under_other_defaults_runs_again_and_keeps_the_old_row(tmp_path):
    old = run_trials([Trial("motor", MOTOR, 0, TINY, defaults="before")], tmp_path)
    seen = []
    new = run_trials([Trial("motor", MOTOR, 0, TINY, defaults="after")], tmp_path,
                     progress=lambda row, done, total: seen.append(row))
    assert len(seen) == 1 and new[0]["defaults"] == "after"  # run again, not resumed
    assert sorted(r["defaults"] for r in read_results(tmp_path)) == ["after", "before"]
    assert old[0]["defaults"] == "before"
    # the sweep command's trials carry the experiment's defaults, which change with a recipe's
    assert experiment_defaults("motor") == fingerprint(MotorExperimentConfig().to_dict())
    assert experiment_defaults("motor") != experiment_defaults("robot")
    assert fingerprint({"a": 1, "b": 2}) == fingerprint({"b": 2, "a": 1}) != fingerprint({"a": 2})
    with pytest.raises(ValueError, match="unknown experiment"):
        experiment_defaults("pendulum")


def test_the_summary_table_takes_medians_and_counts_unsettled_seeds_as_worst():
    rows = [{"status": "ok", "set.epsilon": "0.1", "optimality_ratio.air": r,
             "settled_fraction.air": f} for r, f in ((1.0, 1.0), (3.0, 0.9), (None, 0.0))]
    rows.append({"status": "error", "set.epsilon": "0.1"})
    line = summary_table(rows)[2]
    assert line == "| epsilon=0.1 | air | 3 | 3.00 | inf | 1 of 3 |"


def test_the_summary_table_gives_each_setting_only_the_loads_it_was_evaluated_on():
    rows = [{"status": "ok", "set.motor": '"a"', "optimality_ratio.air": 1.5,
             "settled_fraction.air": 1.0},
            {"status": "ok", "set.motor": '"b"', "optimality_ratio.nominal": 2.0,
             "settled_fraction.nominal": 0.5}]
    assert summary_table(rows)[2:] == ['| motor="a" | air | 1 | 1.50 | 1.50 | 1 of 1 |',
                                       '| motor="b" | nominal | 1 | 2.00 | 2.00 | 0 of 1 |']


def test_the_summary_plot_labels_its_columns_below_the_axis_and_marks_the_bound(tmp_path,
                                                                              monkeypatch):
    import nfqdrive.evaluation.figures as figures_module

    drawn = {}
    real_save = figures_module.save

    def keep(plt, fig, path):
        drawn["fig"] = fig
        return real_save(plt, fig, path)

    monkeypatch.setattr(figures_module, "save", keep)
    rows = [{"status": "ok", "set.epsilon": e, "optimality_ratio.air": r}
            for e, r in (("0.1", 1.0), ("0.1", 1.2), ("0.3", 2.5))]
    assert summary_plot(rows, tmp_path / "s.png") == tmp_path / "s.png"
    ax = drawn["fig"].axes[0]
    assert [t.get_text() for t in ax.get_xticklabels()] == ["air\nepsilon=0.1",
                                                            "air\nepsilon=0.3"]
    assert not ax.texts  # nothing written over the dots, which crowd at ratio 1
    assert [line.get_ydata()[0] for line in ax.get_lines() if line.get_linestyle() == ":"] \
        == [1.0]
    assert summary_plot([{"status": "ok", "set.epsilon": "0.1"}], tmp_path / "t.png") is None


def test_two_local_workers_and_ray_give_the_same_table(tmp_path):
    trials = [Trial("motor", MOTOR, seed, TINY) for seed in (0, 1)]
    one = run_trials(trials, tmp_path / "one")
    two = run_trials(trials, tmp_path / "two", workers=2)
    assert figures(one) == figures(two)
    pytest.importorskip("ray")
    on_ray = run_trials(trials, tmp_path / "ray", backend="ray", workers=2)
    assert figures(one) == figures(on_ray)


def test_the_sweep_command_runs_a_grid_and_draws_its_summary(tmp_path):
    args = ["sweep", "--experiment", "motor", "--seeds", "0:1", "--out", str(tmp_path)]
    for name, value in TINY.items():
        args += ["--set", f"{name}={value}".replace(" ", "").replace("'", '"')]
    result = CliRunner().invoke(app, [*args, "--grid", "epsilon=0.1,0.3"])
    assert result.exit_code == 0, result.output
    rows = read_results(tmp_path)
    assert sorted(r["set.epsilon"] for r in rows) == ["0.1", "0.3"]
    assert {r["defaults"] for r in rows} == {experiment_defaults("motor")}
    assert (tmp_path / "summary.png").exists()
    summary = (tmp_path / "summary.md").read_text()
    assert "epsilon=0.1" in summary and "epsilon=0.3" in summary and "| air | 1 |" in summary
    assert f"2 trial(s)' controllers are under {tmp_path / 'trials'}" in result.output
    write_results(tmp_path, [{**r, "code": None} for r in rows])  # from before codes were kept
    resumed = CliRunner().invoke(app, [*args, "--grid", "epsilon=0.1,0.3"])
    assert resumed.exit_code == 0, resumed.output
    assert "2 finished trial(s) here were measured by other code (unrecorded" in resumed.output
    assert "--rerun-stale" in resumed.output and "[1/" not in resumed.output  # none run again
    bad = CliRunner().invoke(app, ["sweep", "--out", str(tmp_path / "x"), "--set", "episodes"])
    assert bad.exit_code == 2 and "field=value" in bad.output


def test_a_trial_other_code_finished_is_reported_kept_or_measured_again_keeping_the_old_row(
        tmp_path):
    trial = Trial("motor", MOTOR, 0, TINY)
    first = run_trials([trial], tmp_path)
    assert first[0]["code"] == code_version() and not stale([trial], tmp_path)
    old = {**first[0], "code": "0123456789ab", "optimality_ratio.air": 99.0}
    write_results(tmp_path, [old])  # as if an older nfqdrive had measured it
    assert [r["code"] for r in stale([trial], tmp_path)] == ["0123456789ab"]
    kept = run_trials([trial], tmp_path)
    assert kept[0]["optimality_ratio.air"] == 99.0  # reported, not silently replaced
    again = run_trials([trial], tmp_path, rerun_stale=True)
    assert again[0]["code"] == code_version()
    assert again[0]["optimality_ratio.air"] == first[0]["optimality_ratio.air"]
    assert [r["optimality_ratio.air"] for r in read_results(tmp_path, SUPERSEDED)] == [99.0]
    assert not stale([trial], tmp_path)


def test_the_code_version_changes_with_the_source(tmp_path, monkeypatch):
    import nfqdrive.trials as runner

    package = tmp_path / "pkg"
    package.mkdir()
    (package / "trials.py").write_text("x = 1\n")
    monkeypatch.setattr(runner, "__file__", str(package / "trials.py"))
    runner.code_version.cache_clear()
    try:
        before = runner.code_version()
        (package / "trials.py").write_text("x = 2\n")
        runner.code_version.cache_clear()
        assert runner.code_version() != before and len(before) == 12
    finally:
        monkeypatch.undo()
        runner.code_version.cache_clear()


SLOW_TRIAL = '''
import os, time
from pathlib import Path

def trial(settings, seed):
    Path(settings["dir"], f"worker{seed}").write_text(str(os.getpid()))
    time.sleep(120)
    return {}
'''

SWEEP = '''
import sys
sys.path.insert(0, sys.argv[1])
from nfqdrive.trials import Trial, run_trials
trials = [Trial("slow", "slow_trial:trial", seed, {"dir": sys.argv[1]}) for seed in (0, 1)]
run_trials(trials, sys.argv[1] + "/out", workers=2)
'''


def _running(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie (Linux /proc)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads Linux's /proc")
def test_local_workers_end_when_the_sweep_is_killed(tmp_path):
    """A sweep killed outright (SIGKILL: no handler runs) leaves no worker running trials."""
    (tmp_path / "slow_trial.py").write_text(SLOW_TRIAL)
    sweep = subprocess.Popen([sys.executable, "-c", SWEEP, str(tmp_path)])
    try:
        files = [tmp_path / "worker0", tmp_path / "worker1"]
        deadline = time.monotonic() + 90
        while not all(f.exists() and f.read_text() for f in files):
            assert time.monotonic() < deadline and sweep.poll() is None, "workers never started"
            time.sleep(0.2)
        workers = [int(f.read_text()) for f in files]
        assert all(_running(pid) for pid in workers)
    finally:
        sweep.kill()
        sweep.wait()
    deadline = time.monotonic() + 15
    while any(_running(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = [pid for pid in workers if _running(pid)]
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, "workers outlived their sweep"
