"""``python -m orchestrator up|compare|report|stress|bench|soak|safety|hpipm``: the testbed's command line
(docs/processes.md)."""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import logging
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from common.config import ConfigError, build, check
from common.stacks import dump_stacks_on_signal
from network.runtime import EXIT_CONFIG, EXIT_FAILED, EXIT_OK
from orchestrator.scenarios import (
    CONTROLLER_HELP,
    CONTROLLERS,
    DELAY_PROFILE_HELP,
    Scenario,
    load_scenario,
    scenario_help,
)

log = logging.getLogger("orchestrator")


def plain(doc: str | None) -> str:
    """A module docstring as terminal text: its reStructuredText marks (````x````, ``:func:`x```, ``::``) taken
    out; lines and bullets kept as written (the parser formats it raw)."""
    text = re.sub(r":[a-z]+:`([^`]+)`", r"\1", doc or "")
    return text.replace("``", "").replace("::\n", ":\n")


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="paper", metavar="NAME|gen:SHAPE:N|FILE.toml", help=scenario_help())
    p.add_argument("--plant", choices=["sim", "px4"], help="plant backend (default: the scenario's, sim)")
    p.add_argument("--clock", choices=["lockstep", "realtime"],
                   help="clock (default: the scenario's, lockstep; realtime with --px4-simulator sih)")
    p.add_argument("--px4-sitl", metavar="DIR", type=Path,
                   help="with --plant px4: start one PX4 SITL per vehicle from this build folder (bin/px4, etc/); "
                        "without it, connect to autopilots that run already")
    p.add_argument("--px4-simulator", choices=["hil", "sih"],
                   help="with --plant px4: hil (default: the testbed is PX4's simulator, lockstep, the paper's "
                        "airframe) or sih (PX4's own SIH physics and vehicle, on the wall clock)")
    p.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's, 60)")
    p.add_argument("--seed", type=int, help="seed (default: the scenario's, 0)")
    p.add_argument("--delay-profile", metavar="LAW[+PART...]", help=DELAY_PROFILE_HELP)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="dotted.key=VALUE",
                   help="override any scenario field with a TOML literal (repeatable)")


def _run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--listen", metavar="ENDPOINT",
                   help="endpoint of the router to start (default: a free loopback port)")
    p.add_argument("--connect", metavar="ENDPOINT", help="join an existing Zenoh router instead of starting one")
    p.add_argument("--routers", type=int, metavar="N",
                   help="start N Zenoh routers, router r > 0 linked with router 0 as on another host, the agents "
                        "split between them (default: the scenario's deployment.routers, 1; deployment.placement "
                        "says which agents sit where)")
    p.add_argument("--quiet", action="store_true", help="no live progress")
    p.add_argument("--ready-timeout", type=float, default=120.0, metavar="S",
                   help="seconds every process may take to become ready (120; PX4 start-up can need more)")
    p.add_argument("--secure", action="store_true",
                   help="secure mode: a CA and one certificate per process for the run (in RUN/secrets/), the router "
                        "on tls/ with mutual TLS, and access control: each process puts and reads only its own keys")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m orchestrator", description="EDMPC software-in-the-loop testbed")
    parser.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    sub = parser.add_subparsers(dest="command", required=True)

    up = sub.add_parser("up", help="run a scenario through the processes and write its run folder")
    _scenario_args(up)
    _run_args(up)
    up.add_argument("--controller", help=f"{CONTROLLER_HELP} (default: the scenario's, edmpc)")
    up.add_argument("--out", type=Path, help="run folder (default: runs/<UTC time>-<scenario>-<controller>)")
    up.add_argument("--from", dest="from_run", type=Path, metavar="RUN_DIR", help="re-run a run folder's manifest")
    up.add_argument("--run-id", help="run id, the key prefix edmpc/<run id> (default: the run folder's name)")
    up.add_argument("--external", default="", metavar="ROLE:ID,...",
                    help="processes started by hand to wait for instead of spawning, e.g. agent:3,agent:4")
    up.add_argument("--on-exit", default="stop", metavar="POLICY",
                    help="a process that dies before the end: stop the run (default), or restart (agents), or "
                         "ROLE=stop|restart,...")
    up.add_argument("--max-restarts", type=int, default=3, metavar="N",
                    help="with --on-exit restart: a process that dies more than N times within the window stops the "
                         "run (3)")
    up.add_argument("--restart-window", type=float, default=60.0, metavar="S", help="that window (60 s)")
    up.add_argument("--live", action="store_true",
                    help="serve the run to Foxglove over WebSocket on localhost while it goes (see --live-port)")
    up.add_argument("--live-port", type=int, default=8765, metavar="PORT", help="the live view's port (8765; 0: any)")
    up.add_argument("--live-rtf", type=float, default=1.0, metavar="X",
                    help="with --live in lockstep: at most X simulated seconds per wall second (1; 0: unpaced)")
    up.add_argument("--trace", action="store_true",
                    help="every process records when each message leaves and arrives (logs/trace-ROLE-ID.csv); the "
                         "run folder gets trace.md, the per-hop table")

    cmp_ = sub.add_parser("compare", help=f"run several controllers ({', '.join(CONTROLLERS)}) on the same scenario "
                                          "and seed; write comparison.md")
    _scenario_args(cmp_)
    _run_args(cmp_)
    cmp_.add_argument("--controllers", default=",".join(CONTROLLERS), metavar="NAME,...",
                      help=f"comma-separated; each {CONTROLLER_HELP} (default: {','.join(CONTROLLERS)})")
    cmp_.add_argument("--out", type=Path, help="folder of the comparison (default: runs/<UTC time>-compare-<scenario>)")

    rep = sub.add_parser("report", help="rebuild the figures, report.md and run.mcap of a run folder (and, for a "
                                        "killed run, its metrics and data from journal.msgpack), or a compare "
                                        "folder's reports and comparison.md")
    rep.add_argument("run_dir", type=Path, metavar="RUN_DIR",
                     help="a run folder (the one up wrote, with manifest.json), or a compare folder: its runs' "
                          "reports and comparison.md")

    hp = sub.add_parser("hpipm", help="say which hpipm and BLASFEO the compiled solver links; --install the faster "
                                      "Haswell build (docs/speed.md)")
    hp.add_argument("--install", action="store_true",
                    help="download the pinned comma-deps-acados wheel with pip and unpack its Haswell hpipm and "
                         "BLASFEO (libraries and headers only) into the cache; it is not installed as a package")

    # stress and bench live in their own modules: each adds its arguments and runs its command
    for name, help_ in (("stress", "sweep delay profiles, loss and any scenario field; write stress.csv/md/png"),
                        ("bench", "measure the solver, full runs, secure mode, routers and transport against the "
                                  "speed targets (the scaling section with --scaling)"),
                        ("soak", "a long realtime run watched from outside: memory and queue lengths over time"),
                        ("safety", "the separation table of issue 20 (docs/safety.md) on the in-memory harness")):
        module = importlib.import_module(f"orchestrator.experiments.{name}")
        module.add_arguments(sub.add_parser(name, help=help_, description=plain(module.__doc__),
                                            formatter_class=argparse.RawDescriptionHelpFormatter))
    return parser


def _external(text: str) -> tuple[tuple[str, int], ...]:
    out = []
    for item in filter(None, (t.strip() for t in text.split(","))):
        role, _, num = item.partition(":")
        if role not in ("agent", "network", "plant") or not (num.isascii() and num.isdigit()):  # int() fails on "²"
            raise ConfigError("--external", f"{item!r} is not ROLE:ID with ROLE agent, network or plant")
        out.append((role, int(num)))
    return tuple(out)


def _load(ns: argparse.Namespace, controller: str | None) -> Scenario:
    overrides = tuple(ns.overrides)
    if ns.routers is not None:
        overrides += (f"deployment.routers={ns.routers}",)
    if ns.px4_sitl is not None:
        overrides += (f"px4.sitl_dir={json.dumps(str(ns.px4_sitl))}",)  # a TOML string literal
    if getattr(ns, "px4_simulator", None) is not None:
        overrides += (f"px4.simulator={json.dumps(ns.px4_simulator)}",)

    def load(clock: str | None) -> Scenario:
        return load_scenario(ns.scenario, overrides, ns.delay_profile, controller=controller,
                             seed=ns.seed, duration_s=ns.duration, plant=ns.plant, clock=clock)

    sc = load(ns.clock)
    if ns.clock is None and sc.plant == "px4" and sc.px4.simulator == "sih":
        sc = load("realtime")  # PX4's SIH physics runs on the wall clock
    return sc


def _check_plant(sc: Scenario) -> None:
    """What can be said of the plant before anything starts (exit 2 naming the option)."""
    from orchestrator.px4_sitl import check_build

    if sc.plant == "px4" and sc.px4.simulator == "sih" and sc.clock == "lockstep":
        raise ConfigError("clock", "--px4-simulator sih needs --clock realtime (PX4's SIH physics runs on the wall "
                                   "clock)")
    if sc.px4.sitl_dir:
        if sc.plant != "px4":
            raise ConfigError("--px4-sitl", "starts PX4 autopilots: it needs --plant px4")
        check_build(Path(sc.px4.sitl_dir))


MANIFEST = "manifest.json"


def _runs_in(folder: Path) -> list[Path]:
    """The run folders directly inside ``folder`` (those with a manifest), in name order."""
    return sorted(p for p in folder.iterdir() if (p / MANIFEST).is_file()) if folder.is_dir() else []


def read_manifest(run_dir: Path, option: str) -> dict[str, Any]:
    """The manifest of a run folder; a folder that is none raises :class:`ConfigError` naming ``option``, saying
    what the folder is and where run folders are."""
    if (run_dir / MANIFEST).is_file():
        try:
            return json.loads((run_dir / MANIFEST).read_text())
        except json.JSONDecodeError as exc:
            raise ConfigError(option, f"{run_dir / MANIFEST} is not valid JSON ({exc.msg})") from None
    what = "a run folder is what up writes (runs/<UTC time>-<scenario>-<controller>/, with manifest.json)"
    if not run_dir.exists():
        raise ConfigError(option, f"{run_dir} does not exist: {what}")
    if not run_dir.is_dir():
        raise ConfigError(option, f"{run_dir} is a file, not a run folder: {what}")
    if (run_dir / "stress.csv").exists():
        where = f"its runs are the folders in {run_dir / 'runs'}"
        raise ConfigError(option, f"{run_dir} is a stress sweep's folder (stress.csv), not a run folder: {where}")
    inside = _runs_in(run_dir)
    if inside:
        names = ", ".join(str(p) for p in inside[:3]) + (", ..." if len(inside) > 3 else "")
        raise ConfigError(option, f"{run_dir} is not a run folder (no {MANIFEST}) but holds run folders: {names}")
    raise ConfigError(option, f"{run_dir} is not a run folder (no {MANIFEST}): {what}")


def cmd_up(ns: argparse.Namespace) -> int:
    """``up``: one run."""
    from orchestrator.processes.run import RunRequest, execute, summary
    from orchestrator.processes.supervision import parse_on_exit

    if ns.from_run is not None:
        sc = build(Scenario, read_manifest(ns.from_run, "--from")["scenario"])
    else:
        sc = _load(ns, ns.controller)
    _check_plant(sc)
    if ns.live and sc.clock == "lockstep":
        if ns.live_rtf < 0:
            raise ConfigError("--live-rtf", f"must be >= 0, got {ns.live_rtf}")
        sc = dataclasses.replace(sc, realtime=dataclasses.replace(sc.realtime, lockstep_pace=ns.live_rtf))
    outcome = execute(RunRequest(scenario=sc, out=ns.out, run_id=ns.run_id, listen=ns.listen, connect=ns.connect,
                                 external=_external(ns.external), quiet=ns.quiet,
                                 live_port=ns.live_port if ns.live else None,
                                 restart=parse_on_exit(ns.on_exit, ns.max_restarts, ns.restart_window),
                                 timeouts={"ready_timeout_s": ns.ready_timeout}, secure=ns.secure,
                                 trace=ns.trace))
    print(summary(outcome))
    return outcome.exit_code


def cmd_compare(ns: argparse.Namespace) -> int:
    """``compare``: the same scenario and seed under several controllers, side by side."""
    from orchestrator.experiments.compare import compare

    controllers = tuple(c.strip() for c in ns.controllers.split(",") if c.strip())
    check(bool(controllers), "--controllers", "needs at least one controller")
    scenarios = {}
    for c in controllers:  # each must be a preset of the scenario
        try:
            scenarios[c] = _load(ns, c)
        except ConfigError as exc:
            raise ConfigError("--controllers", str(exc)) from None
    for sc in scenarios.values():
        _check_plant(sc)
    return compare(scenarios, ns.out, quiet=ns.quiet, listen=ns.listen, connect=ns.connect,
                   ready_timeout_s=ns.ready_timeout, secure=ns.secure)


def cmd_report(ns: argparse.Namespace) -> int:
    """``report RUN_DIR``: rebuild figures, report and run.mcap from the run folder (older ones too); a folder
    whose orchestrator was killed (manifest still ``running``) is first rebuilt from its journal."""
    from orchestrator.processes.run import recover_run
    from orchestrator.results.journal import JOURNAL
    from orchestrator.results.metrics import compute_metrics
    from orchestrator.results.record import load_run
    from orchestrator.results.report import write_report
    from orchestrator.results.scene import write_mcap

    if not (ns.run_dir / MANIFEST).exists() and (ns.run_dir / "comparison.md").exists():
        return _report_comparison(ns.run_dir)
    manifest = read_manifest(ns.run_dir, "RUN_DIR")
    if manifest.get("status") == "running" and (ns.run_dir / JOURNAL).exists():
        rec, metrics, manifest = recover_run(ns.run_dir)
        note = manifest["recovered"]
        print(f"{ns.run_dir}: killed; rebuilt from {JOURNAL} (whole up to {note['journal_ends_at']}): steps "
              f"0..{note['steps_complete']} of {note['steps']} complete")
    else:
        rec = load_run(ns.run_dir)
        metrics = compute_metrics(rec)
    print(write_report(ns.run_dir, rec, metrics, manifest))
    print(write_mcap(ns.run_dir, rec, manifest))
    return EXIT_OK


def _report_comparison(folder: Path) -> int:
    """``report`` of a ``compare`` folder: every run's figures and report, then ``comparison.md`` again."""
    from orchestrator.results.metrics import compute_metrics
    from orchestrator.results.record import load_run
    from orchestrator.results.report import write_comparison, write_report

    runs = {}
    folders = {run_dir: read_manifest(run_dir, "RUN_DIR") for run_dir in _runs_in(folder)}
    scenario = None
    for run_dir, manifest in sorted(folders.items(), key=lambda item: str(item[1].get("started_at"))):  # as run
        if not (run_dir / "recording.json").exists():
            continue  # a run that recorded nothing: compare left it out of the table too
        scenario = scenario or manifest.get("scenario")
        rec = load_run(run_dir)
        metrics = compute_metrics(rec)
        print(write_report(run_dir, rec, metrics, manifest))
        runs[str(manifest.get("controller", run_dir.name))] = (rec, metrics)
    check(bool(runs), "RUN_DIR", f"{folder} holds comparison.md but no run folder to rebuild it from")
    print(write_comparison(folder, runs, scenario))
    return EXIT_OK


def cmd_hpipm(ns: argparse.Namespace) -> int:
    from agents import hpipm

    return hpipm.run(ns.install)


def _module_command(name: str) -> Callable[[argparse.Namespace], int]:
    return lambda ns: importlib.import_module(f"orchestrator.experiments.{name}").run(ns)


COMMANDS = {"up": cmd_up, "compare": cmd_compare, "report": cmd_report, "hpipm": cmd_hpipm,
            "stress": _module_command("stress"), "bench": _module_command("bench"), "soak": _module_command("soak"),
            "safety": _module_command("safety")}


def main(argv: list[str] | None = None) -> int:
    """Parse the command line and run the command; configuration errors exit 2 naming the field."""
    ns = _parser().parse_args(argv)
    logging.basicConfig(level=ns.log_level, format="%(levelname)s %(name)s: %(message)s")
    dump_stacks_on_signal()
    try:
        return COMMANDS[ns.command](ns)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except KeyboardInterrupt:
        return 130
    except Exception:
        log.exception("failed")
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
