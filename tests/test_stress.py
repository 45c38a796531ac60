"""``python -m orchestrator stress``: option parsing and grid expansion, the outputs and exit codes with a
stand-in for the runs, and (marker ``stress``) a reduced sweep through real processes, locally and on a local Dask
cluster."""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import os
import signal
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest

from network.bus import free_tcp_port
from orchestrator.__main__ import main
from orchestrator.experiments import stress
from orchestrator.experiments.stress import grid, pool, tables
from tests.conftest import Cli, pid_alive, wait_for


def parse(*argv: str) -> grid.StressConfig:
    parser = argparse.ArgumentParser()
    stress.add_arguments(parser)
    return grid.config_from_args(parser.parse_args(list(argv)))


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


# ------------------------------------------------------------------------------------------ grid and options
@pytest.mark.unit
def test_defaults_are_the_full_sweep() -> None:
    cfg = parse()
    assert cfg.max_delays == (1, 2, 4, 6, 8, 12) and cfg.losses == (0.0, 0.1, 0.3)
    assert cfg.controllers == ("edmpc", "dmpc") and cfg.seeds == 3 and cfg.scenario == "paper"
    assert [t.text for t in cfg.profiles] == ["uniform"]
    points = grid.expand(cfg)
    assert len(points) == 6 * 3 * 2 * 3 == len({p.run_key for p in points})
    texts = {p.delay_profile for p in points}
    assert {"none", "none+loss:p=0.1", "uniform:min=1,max=4", "uniform:min=1,max=12+loss:p=0.3"} <= texts
    assert {p.seed for p in points} == {0, 1, 2}


@pytest.mark.unit
@pytest.mark.parametrize(("extra", "in_memory"), [
    ((), True),  # the default: lockstep, sim plant
    (("--processes",), False),
    (("--set", "clock=realtime"), False),  # realtime needs the processes' own clocks
])
def test_lockstep_sim_runs_go_on_the_in_memory_harness_unless_processes_is_given(
        extra: tuple[str, ...], in_memory: bool, tmp_path: Path) -> None:
    cfg = parse("--max-delay", "1,4", "--loss", "0", "--seeds", "1", "--controllers", "edmpc", *extra)
    tasks, _ = pool.plan_tasks(cfg, grid.expand(cfg), tmp_path)
    assert len(tasks) == 2 and {t.in_memory for t in tasks} == {in_memory}


@pytest.mark.unit
def test_each_law_is_instantiated_with_tau_bar_and_composed_with_loss() -> None:
    cfg = parse("--profiles", "uniform,spikes:p=0.1,reorder,constant", "--max-delay", "1,4",
                "--loss", "0,0.2", "--controllers", "edmpc", "--seeds", "2")
    points = grid.expand(cfg)
    assert len(points) == 4 * 2 * 2 * 2
    by = {(p.profile, p.max_delay_steps, p.loss): p.delay_profile for p in points}
    assert by[("uniform", 4, 0.0)] == "uniform:min=1,max=4"
    assert by[("spikes:p=0.1", 4, 0.2)] == "spikes:base=1,max=4,p=0.1+loss:p=0.2"
    assert by[("reorder", 4, 0.2)] == "reorder:min=1,max=4+loss:p=0.2"
    assert by[("constant", 4, 0.0)] == "constant:tau=4"
    assert {by[(t.text, 1, 0.2)] for t in cfg.profiles} == {"none+loss:p=0.2"}  # τ̄ = 1 is the ideal network
    # τ̄ = 1 is one run whatever the law: the grid points share it
    tasks, run_of = pool.plan_tasks(cfg, points, Path("/tmp/x"))
    assert len(tasks) == 2 * 2 + 4 * 2 * 2
    assert len({run_of[i] for i, p in enumerate(points) if p.max_delay_steps == 1}) == 2 * 2
    assert all(t.scenario.controller == "edmpc" for t in tasks)
    assert len({t.run_id for t in tasks}) == len({t.run_dir for t in tasks}) == len(tasks)


@pytest.mark.unit
def test_profile_items_keep_their_parameters_and_extra_parts() -> None:
    assert grid._items("spikes:p=0.1,base=2,uniform") == ["spikes:p=0.1,base=2", "uniform"]
    assert grid._items("uniform+burst:p_gb=0.05,p_bg=0.3,reorder") == ["uniform+burst:p_gb=0.05,p_bg=0.3",
                                                                         "reorder"]
    assert grid._items("uniform;spikes:p=0.3") == ["uniform", "spikes:p=0.3"]
    t = grid.parse_template("uniform:min=2+burst:p_gb=0.05,p_bg=0.3")
    assert t.instantiate(6) == "uniform:min=2,max=6+burst:p_gb=0.05,p_bg=0.3"
    assert t.instantiate(1) == "none+burst:p_gb=0.05,p_bg=0.3"
    assert grid.parse_template("none").instantiate(8) == "none"


@pytest.mark.unit
def test_sweep_values_are_applied_with_set_semantics() -> None:
    cfg = parse("--max-delay", "4", "--loss", "0", "--controllers", "edmpc", "--seeds", "1",
                "--sweep", "trigger.max_interval_steps=3;7", "--sweep", "broadcast.padding=hold;velocity",
                "--set", "disturbance.bound=0.01", "--duration", "5")
    points = grid.expand(cfg)
    assert len(points) == 4
    tasks, _ = pool.plan_tasks(cfg, points, Path("/tmp/x"))
    got = {(t.scenario.trigger.max_interval_steps, t.scenario.broadcast.padding) for t in tasks}
    assert got == {(3, "hold"), (3, "velocity"), (7, "hold"), (7, "velocity")}
    assert all(t.scenario.disturbance.bound == 0.01 and t.scenario.duration_s == 5.0 for t in tasks)
    assert tables.csv_columns(cfg.sweep_keys)[4:6] == ["trigger.max_interval_steps", "broadcast.padding"]


@pytest.mark.unit
@pytest.mark.parametrize(("args", "option"), [
    (["--max-delay", "0,4"], "--max-delay"),
    (["--max-delay", "two"], "--max-delay"),
    (["--loss", "1.5"], "--loss"),
    (["--loss", "0,x"], "--loss"),
    (["--profiles", "loss"], "--profiles"),
    (["--profiles", "uniform:foo=1"], "--profiles"),
    (["--profiles", "uniform:min=5", "--max-delay", "4"], "--profiles"),
    (["--profiles", "uniform+loss:p=0.1", "--loss", "0.2"], "--profiles"),
    (["--controllers", "edmpc,mpc"], "--controllers"),
    (["--seeds", "0"], "--seeds"),
    (["--jobs", "0"], "--jobs"),
    (["--duration", "-1"], "--duration"),
    (["--sweep", "trigger.max_interval_steps"], "--sweep"),
    (["--sweep", "trigger.max_interval_steps=3;abc"], "--sweep"),
    (["--sweep", "trigger.no_such_key=1;2"], "--sweep"),
    (["--sweep", "network.profile=none;uniform:min=1,max=2"], "--sweep"),
    (["--set", "seed=4"], "--set"),
    (["--set", "trigger.zeta=[1]"], "--set"),
    (["--scenario", "no-such-scenario"], "--scenario"),
])
def test_bad_options_exit_2_naming_the_option(args: list[str], option: str, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["stress", "--out", str(tmp_path / "s"), *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {option}"), err
    assert not (tmp_path / "s").exists()  # nothing ran


# ------------------------------------------------------------------------------- outputs and exit codes
def fake_fields(error: float, solves: int = 100) -> dict[str, float | int | None]:
    return {**dict.fromkeys(tables.METRIC_COLUMNS, 0), "distance_error_min_m": -error / 2,
            "distance_error_max_m": error, "distance_error_abs_max_m": error,
            "distance_error_rms_m": error / 3, "solves": solves, "broadcasts": solves // 2,
            "aoi_max_steps": 9}


@pytest.mark.unit
def test_outputs_and_exit_3_naming_the_failed_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    def fake_runs(tasks: Sequence[pool.RunTask], jobs: int,
                  on_result: Callable[[pool.RunResult], None]) -> list[pool.RunResult]:
        out = []
        for t in tasks:
            tau = t.scenario.network.profile
            if "max=4" in tau and "loss" in tau:
                result = pool.RunResult(t.index, "failed", "agent 3 (pid 1) exited with code 1", {}, 1.0)
            elif "max=4" in tau:
                result = pool.RunResult(t.index, "diverged", "", fake_fields(7.5), 1.0)
            else:
                result = pool.RunResult(t.index, "completed", "", fake_fields(0.05), 1.0)
            on_result(result)
            out.append(result)
        return out

    monkeypatch.setattr(pool, "run_tasks", fake_runs)
    out = tmp_path / "s"
    code = main(["stress", "--out", str(out), "--max-delay", "1,4", "--loss", "0,0.1", "--seeds", "1",
                 "--controllers", "edmpc,dmpc"])
    assert code == 3
    captured = capsys.readouterr()
    failed = [line for line in captured.err.splitlines() if line.startswith("failed:")]
    assert len(failed) == 2 and all("agent 3" in line and "-t4-l0.1-" in line for line in failed)
    assert "[8/8]" in captured.out
    rows = read_csv(out / "stress.csv")
    assert len(rows) == 8 and list(rows[0]) == tables.csv_columns(())
    assert {(r["max_delay_steps"], r["loss"], r["status"]) for r in rows} == {
        ("1", "0.0", "completed"), ("1", "0.1", "completed"), ("4", "0.0", "diverged"),
        ("4", "0.1", "failed")}
    md = (out / "stress.md").read_text()
    assert "| 4 | **7.500** ✗ | failed |" in md
    assert "edmpc, loss 0: holds up to τ̄ = 1, breaks at τ̄ = 4" in md
    assert "## Failed runs" in md and md.count("exited with code 1") == 2
    assert (out / "stress.png").stat().st_size > 10_000


@pytest.mark.stress
def test_a_worker_keeps_nothing_of_a_run_it_made(tmp_path: Path) -> None:
    # a run's nodes and bus hold each other: the harness closes its bus, or a worker's memory grows run by run
    import gc

    from agents.node import AgentNode
    from orchestrator.scenarios import load_scenario

    def nodes() -> set[int]:
        return {id(o) for o in gc.get_objects() if isinstance(o, AgentNode)}

    # the nodes of earlier tests' runs out of the way first: in a long pytest process the cycles they left (those
    # tests' own business) can wait in the oldest generation for many tests (seen in a CI run of all 725)
    gc.collect()
    before = nodes()
    task = pool.RunTask(0, load_scenario("paper", ("duration_s=4.0",), controller="edmpc"), tmp_path / "r", "r",
                        plots=False, in_memory=True)
    assert pool.execute_task(task).status == "completed"
    assert not nodes() - before  # freed by reference counting as the run ended, no collection needed


@pytest.mark.unit
@pytest.mark.parametrize(("args", "jobs"), [((), 5), (("--processes",), grid.DEFAULT_JOBS), (("--jobs", "3"), 3),
                                            (("--set", 'clock="realtime"'), grid.DEFAULT_JOBS)],
                         ids=["in-memory: a core each", "processes", "given", "realtime: through the processes"])
def test_the_default_jobs_are_one_a_core_when_every_run_goes_in_memory(
        args: tuple[str, ...], jobs: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[int] = []

    def fake_runs(tasks: Sequence[pool.RunTask], jobs: int,
                  on_result: Callable[[pool.RunResult], None]) -> list[pool.RunResult]:
        seen.append(jobs)
        return [pool.RunResult(t.index, "completed", "", fake_fields(0.05), 1.0) for t in tasks]

    monkeypatch.setattr(pool, "run_tasks", fake_runs)
    monkeypatch.setattr(pool, "usable_cores", lambda: 5)  # a bigger machine than this one
    out = tmp_path / "s"
    assert main(["stress", "--out", str(out), "--max-delay", "1", "--loss", "0", "--seeds", "1",
                 "--controllers", "edmpc", "--quiet", *args]) == 0
    assert seen == [jobs]
    assert f"with {jobs} jobs at a time" in (out / "stress.md").read_text()


@pytest.mark.unit
def test_a_sweep_that_never_broke_says_so_and_counts_in_words(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    """One job, one seed, every run within the tolerance: stress.md says "1 job", "seed 0" and that where the
    formation breaks is beyond the largest τ̄ tried; stress.png draws the tolerance it judges by."""
    from orchestrator.experiments.stress.plots import plot_stress

    def fake_runs(tasks: Sequence[pool.RunTask], jobs: int,
                  on_result: Callable[[pool.RunResult], None]) -> list[pool.RunResult]:
        out = [pool.RunResult(t.index, "completed", "", fake_fields(0.05), 1.0) for t in tasks]
        for r in out:
            on_result(r)
        return out

    monkeypatch.setattr(pool, "run_tasks", fake_runs)
    out = tmp_path / "s"
    assert main(["stress", "--out", str(out), "--max-delay", "1,4", "--loss", "0", "--seeds", "1", "--jobs", "1",
                 "--controllers", "edmpc", "--tolerance", "0.3", "--quiet"]) == 0
    md = (out / "stress.md").read_text()
    assert "2 grid points, 2 runs (2 completed" in md and "with 1 job at a time, lockstep sim runs" in md
    assert "; seed 0;" in md
    assert ("- edmpc, loss 0: holds (max |e| ≤ 0.3 m) at every τ̄ tried, up to 4 (the largest: where it breaks "
            "is not known)") in md
    rows = [tables.Row(grid.GridPoint("uniform", tau, 0.0, (), "edmpc", 0, f"uniform:min=1,max={tau}"),
                       "completed", tmp_path / f"r{tau}", "", fake_fields(0.05 * tau)) for tau in (1, 4)]
    ax_err = plot_stress(rows, divergence_m=5.0, tolerance_m=0.3).axes[0]
    assert [t.get_text() for t in ax_err.get_legend().get_texts()][-2:] == ["divergence_m", "--tolerance 0.3 m"]
    assert [tuple(line.get_ydata()) for line in ax_err.lines][-1] == (0.3, 0.3)


# ------------------------------------------------------------------------------ the reduced sweep (CI)
@pytest.mark.stress
def test_reduced_sweep_through_real_processes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sweep"
    code = main(["stress", "--processes", "--controllers", "edmpc", "--max-delay", "1,4", "--loss", "0,0.3",
                 "--seeds", "1", "--jobs", "2", "--duration", "20", "--set", "keeping_from_s=10", "--out", str(out)])
    progress = capsys.readouterr().out
    assert code == 0, progress
    assert progress.count("/4] edmpc uniform") == 4
    rows = read_csv(out / "stress.csv")
    assert len(rows) == 4
    assert {(r["delay_profile"], r["controller"], r["seed"]) for r in rows} == {
        ("none", "edmpc", "0"), ("none+loss:p=0.3", "edmpc", "0"), ("uniform:min=1,max=4", "edmpc", "0"),
        ("uniform:min=1,max=4+loss:p=0.3", "edmpc", "0")}
    for r in rows:
        assert r["status"] in ("completed", "diverged"), r
        run_dir = Path(r["run_dir"])
        metrics = json.loads((run_dir / "metrics.json").read_text())
        assert float(r["distance_error_max_m"]) == metrics["formation"]["distance_error_max_m"]
        assert int(r["solves"]) == metrics["totals"]["solves"] > 0
        assert int(r["dropped"]) > 0 if r["loss"] == "0.3" else int(r["dropped"]) == 0
        manifest = json.loads((run_dir / "manifest.json").read_text())
        assert manifest["status"] == r["status"] and manifest["transport"] == "zenoh"
        assert {p["role"] for p in manifest["processes"]} >= {"router", "network", "plant", "agent"}
        assert not [p["pid"] for p in manifest["processes"] if p["pid"] and pid_alive(p["pid"])]
    ideal = next(r for r in rows if r["delay_profile"] == "none")
    assert float(ideal["distance_error_abs_max_m"]) < 0.2
    md = (out / "stress.md").read_text()
    assert "| τ̄ (steps) | loss 0 | loss 0.3 |" in md and "### edmpc" in md
    assert (out / "stress.png").stat().st_size > 10_000


@pytest.mark.stress
def test_the_in_memory_sweep_gives_the_processes_stress_csv(tmp_path: Path) -> None:
    # the default sweep's lockstep runs go on the in-memory harness: the same rows as through the processes
    grid_ = ("--controllers", "edmpc,dmpc", "--max-delay", "4", "--loss", "0.3", "--seeds", "1", "--duration", "6",
             "--set", "keeping_from_s=3", "--quiet")
    memory, processes = tmp_path / "memory" / "sweep", tmp_path / "processes" / "sweep"  # same name: same run ids
    assert main(["stress", *grid_, "--out", str(memory)]) == 0
    assert main(["stress", *grid_, "--processes", "--out", str(processes)]) == 0
    rows = _without_wall_time(memory / "stress.csv")
    assert len(rows) == 2 and {r["status"] for r in rows} == {"completed"} and int(rows[0]["dropped"]) > 0
    assert rows == _without_wall_time(processes / "stress.csv")
    for r in rows:
        run_dir = memory / r["run_dir"]
        manifest = json.loads((run_dir / "manifest.json").read_text())
        assert (manifest["transport"], manifest["processes"], manifest["status"]) == ("in-memory", [], "completed")
        assert (run_dir / "metrics.json").exists() and (run_dir / "timeseries.csv").exists()
    assert "lockstep sim runs on the in-memory harness" in (memory / "stress.md").read_text()
    assert "every run through the processes" in (processes / "stress.md").read_text()


def _running_in_memory(out: Path) -> bool:
    for path in out.glob("runs/*/manifest.json"):
        with contextlib.suppress(json.JSONDecodeError, KeyError):
            manifest = json.loads(path.read_text())
            if manifest["transport"] == "in-memory" and manifest["status"] == "running":
                return True
    return False


@pytest.mark.stress
def test_sigterm_stops_an_in_memory_sweep_and_writes_what_finished(tmp_path: Path, cli: Callable[..., Cli]) -> None:
    out = tmp_path / "sweep"
    # an hour of simulated flight: a run that missed the signal (casadi once swallowed it mid-solve) hangs here
    c = cli("stress", "--controllers", "dmpc", "--max-delay", "1", "--loss", "0", "--seeds", "3", "--jobs", "1",
            "--duration", "3600", out=out)
    wait_for(lambda: _running_in_memory(out), 120, "the first run on the in-memory harness")
    os.kill(c.proc.pid, signal.SIGTERM)
    assert c.wait(60) == 130
    assert "interrupted: 0 of 3 runs finished" in c.output()
    rows = read_csv(out / "stress.csv")
    assert [r["status"] for r in rows] == ["interrupted"]
    manifest = json.loads(next(out.glob("runs/*/manifest.json")).read_text())
    assert manifest["status"] == "interrupted"


def _pids_by_run(out: Path) -> dict[str, list[int]]:
    """The pids each run folder's manifest lists so far."""
    pids: dict[str, list[int]] = {}
    for path in out.glob("runs/*/manifest.json"):
        try:
            pids[path.parent.name] = [p["pid"] for p in json.loads(path.read_text())["processes"] if p["pid"]]
        except (json.JSONDecodeError, KeyError):
            pass  # being rewritten
    return pids


def _run_pids(out: Path) -> list[int]:
    return [pid for pids in _pids_by_run(out).values() for pid in pids]


@pytest.mark.stress
def test_sigterm_stops_the_runs_and_writes_what_finished(tmp_path: Path, cli: Callable[..., Cli]) -> None:
    out = tmp_path / "sweep"
    c = cli("stress", "--processes", "--controllers", "edmpc", "--max-delay", "1", "--loss", "0", "--seeds", "3",
            "--jobs", "1", "--duration", "3600", out=out)
    wait_for(lambda: any(p for p in _run_pids(out)), 180, "the first run's processes")
    os.kill(c.proc.pid, signal.SIGTERM)
    assert c.wait(60) == 130
    assert "interrupted: 0 of 3 runs finished" in c.output()
    rows = read_csv(out / "stress.csv")
    assert [r["status"] for r in rows] == ["interrupted"]
    assert (out / "stress.md").exists()
    assert not [pid for pid in _run_pids(out) if pid_alive(pid)]


# --------------------------------------------------------------------------- the sweep on a Dask cluster
REDUCED = ("--controllers", "edmpc", "--max-delay", "4", "--loss", "0,0.3", "--seeds", "1", "--duration", "5",
           "--set", "keeping_from_s=2")


@pytest.fixture(scope="module")
def dask_cluster() -> Iterator[tuple[Any, Any]]:
    """A local Dask cluster of two one-thread worker processes (daemonic, under nannies, as ``dask worker``
    starts them) and a client of it; closed at the end, workers and all."""
    import distributed

    with (distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
          as cluster, distributed.Client(cluster, set_as_default=False) as client):
        yield cluster, client


def _without_wall_time(path: Path) -> list[dict[str, str]]:
    rows = read_csv(path)
    for r in rows:
        del r["wall_s"]
        r["run_dir"] = str(Path(r["run_dir"]).relative_to(path.parent))
    return rows


@pytest.mark.stress
def test_a_sweep_on_a_dask_cluster_gives_the_pool_s_stress_csv(tmp_path: Path, dask_cluster: tuple[Any, Any],
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    cluster, client = dask_cluster
    local, remote = tmp_path / "pool" / "sweep", tmp_path / "cluster" / "sweep"  # same name: same run ids
    assert main(["stress", *REDUCED, "--out", str(local)]) == 0
    assert main(["stress", *REDUCED, "--out", str(remote), "--scheduler", cluster.scheduler_address]) == 0
    assert "2 runs (2 grid points), 2 at a time" in capsys.readouterr().out
    rows = _without_wall_time(remote / "stress.csv")
    assert len(rows) == 2 and {r["status"] for r in rows} == {"completed"}
    assert rows == _without_wall_time(local / "stress.csv")  # lockstep: the same runs, to the last digit
    for r in rows:  # the workers wrote the run folders where they were told
        assert (remote / r["run_dir"] / "metrics.json").exists()
    assert "on the Dask cluster at tcp://" in (remote / "stress.md").read_text()


def _descendants(client: Any) -> list[int]:
    """The pids of the processes under the cluster's workers (the runs' processes)."""
    import psutil  # a dependency of distributed

    pids = []
    for pid in client.run(os.getpid).values():
        with contextlib.suppress(psutil.NoSuchProcess):
            pids += [p.pid for p in psutil.Process(pid).children(recursive=True)]
    return pids


@pytest.mark.stress
def test_ctrl_c_stops_the_runs_on_the_cluster(tmp_path: Path, dask_cluster: tuple[Any, Any],
                                               cli: Callable[..., Cli]) -> None:
    cluster, client = dask_cluster
    out = tmp_path / "sweep"
    c = cli("stress", "--processes", "--controllers", "edmpc", "--max-delay", "1", "--loss", "0", "--seeds", "3",
            "--duration", "3600", "--scheduler", cluster.scheduler_address, out=out)
    wait_for(lambda: sum(bool(p) for p in _pids_by_run(out).values()) == 2, 120, "a run under way on each worker")
    os.killpg(c.proc.pid, signal.SIGINT)  # what Ctrl-C in its terminal sends
    assert c.wait(60) == 130
    assert "interrupted: 0 of 3 runs finished" in c.output()
    rows = read_csv(out / "stress.csv")
    assert [r["status"] for r in rows] == ["interrupted", "interrupted"]  # the two under way, not the third
    assert not [pid for pid in _run_pids(out) if pid_alive(pid)]
    assert not _descendants(client)
    idle = client.run_on_scheduler(lambda dask_scheduler: not dask_scheduler.tasks)
    assert idle, "the scheduler still holds the sweep's tasks"


UNUSED = f"tcp://127.0.0.1:{free_tcp_port()}"  # nothing listens there


@pytest.mark.unit
@pytest.mark.parametrize(("address", "says"), [
    (UNUSED, f"no Dask scheduler answers at {UNUSED} within 0.5 s"),
    ("http://127.0.0.1:8786", "'http://127.0.0.1:8786' is not a scheduler address"),
])
def test_a_scheduler_that_does_not_answer_exits_2_naming_it(address: str, says: str, tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    from orchestrator.experiments.stress import cluster

    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 0.5)
    assert main(["stress", *REDUCED, "--out", str(tmp_path / "s"), "--scheduler", address]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: --scheduler: {says}"), err
    assert "Traceback" not in err and not (tmp_path / "s").exists()


@pytest.mark.unit
def test_scheduler_without_distributed_exits_2_naming_the_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # as if not installed: import fails
    assert main(["stress", *REDUCED, "--out", str(tmp_path / "s"), "--scheduler", "tcp://127.0.0.1:8786"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --scheduler: needs the distributed package") and "[cluster]" in err, err
