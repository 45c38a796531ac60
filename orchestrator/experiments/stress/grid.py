"""The sweep's configuration and grid: ``--profiles`` templates, the parsed options, the grid points and their
scenarios, checked before any run starts."""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.config import ConfigError, check
from network import profiles as laws
from orchestrator.scenarios import Scenario, load_scenario, parse_override, resolve

DEFAULT_PROFILES = "uniform"
DEFAULT_MAX_DELAYS = "1,2,4,6,8,12"
DEFAULT_LOSSES = "0,0.1,0.3"
DEFAULT_CONTROLLERS = "edmpc,dmpc"
DEFAULT_SEEDS = 3
DEFAULT_JOBS = 2  # runs at a time in the local pool when one of them goes through the processes
DEFAULT_TOLERANCE_M = 0.5
SPIKE_P = 0.2  # the spike probability of ``spikes`` when the item does not give one
RESERVED = {"network.profile": "--profiles/--max-delay/--loss", "controller": "--controllers",
            "seed": "--seeds"}  # keys that dedicated options own


@dataclass(frozen=True)
class ProfileTemplate:
    """A ``--profiles`` item: a delay law whose τ̄ parameters are filled in at each grid point.

    Attributes:
        text: the item as given, e.g. ``uniform``, ``spikes:p=0.1``, ``uniform+burst:p_gb=0.05,p_bg=0.3``.
        law: the delay law's registered name.
        params: the law's parameters fixed by the item (they win over τ̄).
        extra: further profile parts (loss or jitter laws), composed as given.
    """

    text: str
    law: str
    params: tuple[tuple[str, str], ...] = ()
    extra: tuple[str, ...] = ()

    def instantiate(self, tau_max: int) -> str:
        """The delay-law text at τ̄ = ``tau_max`` (``none`` at τ̄ = 1), with the extra parts.

        ``tau`` and ``max`` take τ̄, ``min`` and ``base`` 1, the spike probability :data:`SPIKE_P`, unless the
        item fixes them.
        """
        if tau_max <= 1 or self.law == "none":
            head = "none"
        else:
            cls = laws.LAWS[self.law]
            defaults = {"tau": tau_max, "max": tau_max, "min": 1, "base": 1, "p": SPIKE_P}
            given = dict(self.params)
            values = {f.name: given.get(f.name, defaults.get(f.name)) for f in dataclasses.fields(cls)}
            args = ",".join(f"{k}={v}" for k, v in values.items() if v is not None)
            head = f"{self.law}:{args}" if args else self.law
        return "+".join((head, *self.extra))


@dataclass(frozen=True)
class GridPoint:
    """One cell of the grid.

    Attributes:
        profile: the ``--profiles`` item it came from.
        max_delay_steps: τ̄, the largest delay the profile can draw (steps).
        loss: the ``loss:p`` probability composed with the delay law (0: none).
        sweep: ``(dotted key, TOML literal)`` per ``--sweep``, in option order.
        controller: ``edmpc``, ``dmpc`` or ``decoupled``.
        seed: the run's seed.
        delay_profile: the profile of every link (``--delay-profile`` syntax).
    """

    profile: str
    max_delay_steps: int
    loss: float
    sweep: tuple[tuple[str, str], ...]
    controller: str
    seed: int
    delay_profile: str

    @property
    def run_key(self) -> tuple[Any, ...]:
        """What makes the run: points with the same key share one run."""
        return (self.delay_profile, self.sweep, self.controller, self.seed)


@dataclass(frozen=True)
class StressConfig:
    """The ``stress`` command, parsed and checked.

    Attributes:
        scenario: scenario name or TOML path.
        profiles: the delay-law templates.
        max_delays: τ̄ values (steps ≥ 1), increasing.
        losses: loss probabilities in [0, 1], increasing.
        sweeps: ``(dotted key, (TOML literal, ...))`` per ``--sweep``.
        controllers: controllers to run.
        seeds: number of seeds (0 … seeds − 1).
        jobs: runs at a time (None: :func:`pool.default_jobs` in the local pool, every worker thread of a
            cluster).
        out: the sweep folder (None: ``runs/<UTC time>-stress-<scenario>``).
        duration_s: simulated seconds per run (None: the scenario's).
        overrides: ``--set`` assignments applied to every run.
        tolerance_m: keeping-phase max |distance error| above which the tables say the formation broke (m).
        run_plots: write every run's figures and report.
        quiet: no progress lines.
        scheduler: address of the Dask scheduler to run on (None: the local pool).
        processes: make every run through the processes (router, network, plant, an agent each), as ``up``
            does; otherwise a lockstep run of the sim plant goes on the in-memory harness (the same nodes and
            metrics, a core a run) and only the others through the processes.
    """

    scenario: str = "paper"
    profiles: tuple[ProfileTemplate, ...] = (ProfileTemplate("uniform", "uniform"),)
    max_delays: tuple[int, ...] = (1, 2, 4, 6, 8, 12)
    losses: tuple[float, ...] = (0.0, 0.1, 0.3)
    sweeps: tuple[tuple[str, tuple[str, ...]], ...] = ()
    controllers: tuple[str, ...] = ("edmpc", "dmpc")
    seeds: int = DEFAULT_SEEDS
    jobs: int | None = None
    out: Path | None = None
    duration_s: float | None = None
    overrides: tuple[str, ...] = ()
    tolerance_m: float = DEFAULT_TOLERANCE_M
    run_plots: bool = False
    quiet: bool = False
    scheduler: str | None = None
    processes: bool = False

    def __post_init__(self) -> None:
        """Check the values that the option parser cannot."""
        check(bool(self.profiles), "--profiles", "needs at least one delay law")
        check(bool(self.max_delays) and all(t >= 1 for t in self.max_delays), "--max-delay",
              f"needs integers ≥ 1 (steps), got {self.max_delays}")
        check(bool(self.losses) and all(0.0 <= p <= 1.0 for p in self.losses), "--loss",
              f"needs probabilities in [0, 1], got {self.losses}")
        check(bool(self.controllers), "--controllers", "needs at least one controller")
        check(self.seeds >= 1, "--seeds", f"must be ≥ 1, got {self.seeds}")
        check(self.jobs is None or self.jobs >= 1, "--jobs", f"must be ≥ 1, got {self.jobs}")
        check(self.scheduler is None or bool(self.scheduler.strip()), "--scheduler",
              "needs an address, e.g. tcp://HOST:8786")
        check(self.duration_s is None or self.duration_s > 0, "--duration",
              f"must be > 0 s, got {self.duration_s}")
        check(self.tolerance_m > 0, "--tolerance", f"must be > 0 m, got {self.tolerance_m}")

    @property
    def sweep_keys(self) -> tuple[str, ...]:
        """The swept dotted keys, in option order."""
        return tuple(key for key, _ in self.sweeps)


def _items(text: str) -> list[str]:
    """Split a ``--profiles`` list on ``;``, or on commas that do not separate a law's ``k=v`` parameters."""
    if ";" in text:
        return [t.strip() for t in text.split(";") if t.strip()]
    out: list[str] = []
    for token in (t.strip() for t in text.split(",")):
        if out and "=" in token and ":" not in token.split("=", 1)[0] and "+" not in token:
            out[-1] += "," + token
        elif token:
            out.append(token)
    return out


def parse_template(text: str) -> ProfileTemplate:
    """One ``--profiles`` item: ``LAW[:k=v,...][+PART...]``, LAW a registered delay law.

    Raises:
        ConfigError: naming ``--profiles``.
    """
    head, *extra = (p.strip() for p in text.split("+"))
    name, _, args = (s.strip() for s in head.partition(":"))
    cls = laws.LAWS.get(name)
    delay_laws = ", ".join(n for n, c in laws.LAWS.items() if issubclass(c, laws.DelayLaw))
    check(cls is not None and issubclass(cls, laws.DelayLaw), "--profiles",
          f"{text!r}: {name!r} is not a delay law (one of {delay_laws}); loss goes in --loss or after '+'")
    fields = {f.name for f in dataclasses.fields(cls)}
    params = []
    for item in filter(None, (a.strip() for a in args.split(","))):
        key, eq, value = (s.strip() for s in item.partition("="))
        check(bool(eq) and key in fields and bool(value), "--profiles",
              f"{text!r}: {item!r} is not KEY=VALUE with KEY one of {', '.join(sorted(fields)) or '(none)'}")
        params.append((key, value))
    template = ProfileTemplate(text, name, tuple(params), tuple(extra))
    for tau in (1, 2):  # a law's text must parse at every τ̄; 1 and 2 catch a bad extra part or parameter
        laws.parse_profile(template.instantiate(tau), "--profiles")
    return template


def _int_list(text: str, option: str) -> tuple[int, ...]:
    try:
        values = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ConfigError(option, f"expected comma-separated integers, got {text!r}") from None
    check(bool(values), option, f"expected at least one value, got {text!r}")
    return tuple(sorted(set(values)))


def _float_list(text: str, option: str) -> tuple[float, ...]:
    try:
        values = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ConfigError(option, f"expected comma-separated numbers, got {text!r}") from None
    finite = bool(values) and all(math.isfinite(v) for v in values)
    check(finite, option, f"expected finite numbers, got {text!r}")
    return tuple(sorted(set(values)))


def parse_sweep(text: str) -> tuple[str, tuple[str, ...]]:
    """``dotted.key=V1;V2;...`` into the key and its values (each a TOML literal, checked like ``--set``).

    Raises:
        ConfigError: naming ``--sweep``.
    """
    key, eq, raw = (s.strip() for s in text.partition("="))
    values = tuple(v.strip() for v in raw.split(";") if v.strip())
    check(bool(eq) and bool(key) and bool(values), "--sweep", f"{text!r} is not dotted.key=V1;V2;...")
    check(key not in RESERVED, "--sweep", f"{key!r} is set by {RESERVED.get(key)}")
    for value in values:
        try:
            parse_override(f"{key}={value}")
        except ConfigError as exc:
            raise ConfigError("--sweep", f"{text!r}: {str(exc).split(': ', 1)[-1]}") from None
    check(len(set(values)) == len(values), "--sweep", f"{text!r}: a value appears twice")
    return key, values


def config_from_args(ns: argparse.Namespace) -> StressConfig:
    """The :class:`StressConfig` of parsed options; checks the scenario against every grid point.

    Raises:
        ConfigError: naming the option.
    """
    controllers = tuple(c.strip() for c in ns.controllers.split(",") if c.strip())
    for assignment in ns.overrides:
        key = parse_override(assignment)[0]
        dotted = ".".join(key)
        check(dotted not in RESERVED, "--set", f"{dotted!r} is set by {RESERVED.get(dotted)}")
    sweeps = tuple(parse_sweep(s) for s in ns.sweep)
    keys = [k for k, _ in sweeps]
    check(len(set(keys)) == len(keys), "--sweep", f"a key is swept twice in {keys}")
    cfg = StressConfig(
        scenario=ns.scenario,
        profiles=tuple(parse_template(t) for t in _items(ns.profiles)),
        max_delays=_int_list(ns.max_delay, "--max-delay"),
        losses=_float_list(ns.loss, "--loss"),
        sweeps=sweeps,
        controllers=tuple(dict.fromkeys(controllers)),
        seeds=ns.seeds,
        jobs=ns.jobs,
        out=ns.out,
        duration_s=ns.duration,
        overrides=tuple(ns.overrides),
        tolerance_m=ns.tolerance,
        run_plots=ns.run_plots,
        quiet=ns.quiet,
        scheduler=ns.scheduler,
        processes=ns.processes,
    )
    check_scenarios(cfg, expand(cfg))
    return cfg


def _loss_text(p: float) -> str:
    return f"loss:p={p!r}"


def expand(cfg: StressConfig) -> list[GridPoint]:
    """Every grid point, in the order profile, τ̄, loss, sweep values, controller, seed (duplicates merged).

    A law without a τ̄ parameter (``none``) and τ̄ = 1 give one point per loss, whatever ``--max-delay``.
    """
    points: dict[tuple[Any, ...], GridPoint] = {}
    values = [[(key, v) for v in vals] for key, vals in cfg.sweeps]
    for template in cfg.profiles:
        for tau, p in itertools.product(cfg.max_delays, cfg.losses):
            law = template.instantiate(tau)
            text = law if p == 0 else f"{law}+{_loss_text(p)}"
            spec = laws.parse_profile(text, "--profiles")
            for sweep in itertools.product(*values):
                for controller, seed in itertools.product(cfg.controllers, range(cfg.seeds)):
                    point = GridPoint(template.text, spec.bounds()[1], p, tuple(sweep), controller, seed,
                                      text)
                    points.setdefault((template.text, *point.run_key), point)
    return list(points.values())


def scenario_of(cfg: StressConfig, point: GridPoint) -> Scenario:
    """The scenario of a grid point: ``--set``, then its sweep values, over its profile and controller."""
    overrides = cfg.overrides + tuple(f"{key}={value}" for key, value in point.sweep)
    return load_scenario(cfg.scenario, overrides, point.delay_profile, controller=point.controller,
                         seed=point.seed, duration_s=cfg.duration_s)


def check_scenarios(cfg: StressConfig, points: Sequence[GridPoint]) -> None:
    """Load and resolve the scenario of every distinct run, so a bad value fails before any run starts.

    Raises:
        ConfigError: naming the option the offending value came from (``--set``, ``--sweep``, ...).
    """
    def attempt(option: str, make: Callable[[], Scenario], what: str) -> None:
        try:
            resolve(make())
        except ConfigError as exc:
            raise ConfigError(option, f"{what}: {exc}") from None

    base = cfg.overrides
    attempt("--scenario" if not base else "--set", lambda: load_scenario(cfg.scenario, base), cfg.scenario)
    for controller in cfg.controllers:
        attempt("--controllers", lambda c=controller: load_scenario(cfg.scenario, base, controller=c),
                controller)
    for key, vals in cfg.sweeps:
        for v in vals:
            attempt("--sweep", lambda a=f"{key}={v}": load_scenario(cfg.scenario, (*base, a)), f"{key}={v}")
    seen: set[tuple[Any, ...]] = set()
    for point in points:
        if point.run_key not in seen:
            seen.add(point.run_key)
            option = "--sweep" if point.sweep else "--profiles"
            attempt(option, lambda p=point: scenario_of(cfg, p), point_label(point))


def point_label(point: GridPoint) -> str:
    """How the progress lines and the errors name a grid point."""
    sweep = "".join(f" {k}={v}" for k, v in point.sweep)
    return (f"{point.controller} {point.profile} tau={point.max_delay_steps} loss={point.loss:g}{sweep} "
            f"seed={point.seed}")

