"""Delay profiles: the laws the network emulator draws each link message's delay, loss and jitter from.

Syntax (``--delay-profile`` and ``network.profile``; docs/stress.md)::

    PROFILE := PART ("+" PART)*          PART := NAME [":" KEY "=" VALUE ("," KEY "=" VALUE)*]

A profile holds one delay law (``none`` when no part names one, so ``loss:p=0.3`` means
``none+loss:p=0.3``), any number of different loss laws and at most one jitter law, in any order.
``str(spec)`` is the canonical text: the delay law, then the jitter law, then the loss laws in the order
given, each with all of its parameters (``parse_profile(str(spec)) == spec``). Values are decimal numbers
(exponents without ``+``).

Delay laws (whole sampling periods ≥ 1: a plan computed at step k is usable from k + 1 at the earliest, §4):
``none`` (τ = 1), ``constant:tau``, ``uniform:min,max`` (the paper's τ ∈ [1, 4]: ``uniform:min=1,max=4``),
``spikes:base,max,p`` (``base`` steps, with probability ``p`` a spike uniform on base+1 … max) and
``reorder:min,max`` (uniform, but each message independent: no FIFO clamp, so it breaks Assumption 4).
Loss laws: ``loss:p`` (independent) and ``burst:p_gb,p_bg[,loss_bad=1.0][,loss_good=0.0]`` (Gilbert–Elliott,
one good/bad chain per link that steps once per message on that link). A message is lost if any loss law says
so; every loss law draws on every message. Jitter: ``jitter:ms`` adds a wall-clock delay uniform on [0, ms]
milliseconds in realtime runs only; lockstep runs ignore it. Outages: ``partition:from,to[,links]`` takes the
named links (``links=1->2;1->3``; every link the profile is on without it) down while from ≤ t < to (s, the
send time): their messages are lost, and the other laws draw as if they were not, so a partition changes
nothing outside its window and links. Any number of partitions compose.

Adding a law is one class decorated with :func:`register`: a frozen dataclass whose fields (``int`` or
``float``) are its parameters, subclassing DelayLaw, LossLaw or JitterLaw and overriding ``validate``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar, TypeVar, get_type_hints

import numpy as np

from common.config import ConfigError, check

FIELD = "network.profile"
LAWS: dict[str, type[Law]] = {}
_L = TypeVar("_L", bound="type[Law]")


def register(cls: _L) -> _L:
    """Class decorator: make the law ``cls`` known to :func:`parse_profile` under ``cls.name``."""
    if not cls.name or cls.name in LAWS:
        raise ValueError(f"law name {cls.name!r} is empty or taken")
    LAWS[cls.name] = cls
    return cls


@functools.cache  # a law's fields never change; get_type_hints took 0.5 ms a call, and a profile parse made ~30
def _hints(cls: type) -> dict[str, object]:
    """A law's parameter types."""
    return get_type_hints(cls)


def _fmt(value: float) -> str:
    return repr(value).replace("e+", "e")  # int → "3", float → shortest round-trip text, never a '+'


def _probability(value: float, name: str) -> None:
    check(0.0 <= value <= 1.0, name, f"must be a probability in [0, 1], got {_fmt(value)}")


def _steps(value: int, name: str) -> None:
    check(value >= 1, name, f"must be ≥ 1 step (a plan is usable one step after it is sent), got {value}")


@dataclass(frozen=True)
class Law:
    """A named law whose dataclass fields are its numeric parameters, checked at construction."""

    name: ClassVar[str] = ""
    keys: ClassVar[dict[str, str]] = {}  # the profile's spelling of a parameter where it is not a Python name

    def __post_init__(self) -> None:
        """Check each parameter's type (ints stay ints, numbers become finite floats), then validate."""
        hints = _hints(type(self))
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            is_number = isinstance(value, (int, float)) and not isinstance(value, bool)
            if hints[f.name] is str:
                check(isinstance(value, str), f.name, f"expected text, got {value!r}")
            elif hints[f.name] is int:
                check(is_number and isinstance(value, int), f.name, f"expected an integer, got {value!r}")
            else:
                check(is_number and math.isfinite(value), f.name, f"expected a finite number, got {value!r}")
                object.__setattr__(self, f.name, float(value))
        self.validate()

    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the parameter when the parameters do not make a law."""

    @classmethod
    def spelling(cls, field_name: str) -> str:
        """How the profile text names a parameter."""
        return next((key for key, name in cls.keys.items() if name == field_name), field_name)

    def __str__(self) -> str:
        """Canonical text ``name:k=v,...`` with every parameter (an empty text parameter left out)."""
        params = ",".join(f"{self.spelling(f.name)}={_fmt(v) if not isinstance(v, str) else v}"
                          for f in dataclasses.fields(self) if (v := getattr(self, f.name)) != "")
        return f"{self.name}:{params}" if params else self.name

    @classmethod
    @functools.cache  # static, like the fields; each parse's checks spell out every law's usage
    def usage(cls) -> str:
        """The syntax of this law, e.g. ``uniform:min=INT,max=INT`` or ``burst:...[,loss_bad=1.0]``."""
        hints = _hints(cls)
        out = ""
        for f in dataclasses.fields(cls):
            sep, key = ("," if out else ":"), cls.spelling(f.name)
            kind = {int: "INT", str: "TEXT"}.get(hints[f.name], "NUM")
            if f.default is dataclasses.MISSING:
                out += f"{sep}{key}={kind}"
            else:
                out += f"[{sep}{key}={kind if f.default == '' else _fmt(f.default)}]"
        return cls.name + out


@dataclass(frozen=True)
class DelayLaw(Law):
    """A law for the delay of one message, in whole steps ≥ 1."""

    fifo: ClassVar[bool] = True  # the scheduler clamps delivery to stay in order on the link (Assumption 4)

    def bounds(self) -> tuple[int, int]:
        """Smallest and largest delay this law can produce (steps)."""
        raise NotImplementedError

    def draw(self, rng: np.random.Generator) -> int:
        """One delay (steps)."""
        raise NotImplementedError


@dataclass(frozen=True)
class LossLaw(Law):
    """A law deciding whether a message is lost."""

    def rate(self) -> float:
        """Long-run fraction of messages lost."""
        raise NotImplementedError

    def sampler(self, rng: np.random.Generator) -> Callable[[], bool]:
        """A draw function for one link (it holds the link's own state, if the law has one)."""
        raise NotImplementedError


@dataclass(frozen=True)
class JitterLaw(Law):
    """A law for extra wall-clock delay (ms), applied in realtime runs only."""

    def draw(self, rng: np.random.Generator) -> float:
        """One jitter (ms, ≥ 0)."""
        raise NotImplementedError


@register
@dataclass(frozen=True)
class NoDelay(DelayLaw):
    """``none``: every message is usable one step after it was sent, nothing added."""

    name = "none"

    def bounds(self) -> tuple[int, int]:  # noqa: D102
        return (1, 1)

    def draw(self, rng: np.random.Generator) -> int:  # noqa: D102
        return 1


@register
@dataclass(frozen=True)
class Constant(DelayLaw):
    """``constant:tau``: every message is delayed by ``tau`` steps (≥ 1)."""

    name = "constant"
    tau: int

    def validate(self) -> None:  # noqa: D102
        _steps(self.tau, "tau")

    def bounds(self) -> tuple[int, int]:  # noqa: D102
        return (self.tau, self.tau)

    def draw(self, rng: np.random.Generator) -> int:  # noqa: D102
        return self.tau


@register
@dataclass(frozen=True)
class Uniform(DelayLaw):
    """``uniform:min,max``: delay uniform on the integers min … max steps (1 ≤ min ≤ max)."""

    name = "uniform"
    min: int
    max: int

    def validate(self) -> None:  # noqa: D102
        _steps(self.min, "min")
        check(self.max >= self.min, "max", f"must be ≥ min = {self.min}, got {self.max}")

    def bounds(self) -> tuple[int, int]:  # noqa: D102
        return (self.min, self.max)

    def draw(self, rng: np.random.Generator) -> int:  # noqa: D102
        return int(rng.integers(self.min, self.max + 1))


@register
@dataclass(frozen=True)
class Reorder(Uniform):
    """``reorder:min,max``: uniform like ``uniform`` but without the FIFO clamp (violates Assumption 4)."""

    name = "reorder"
    fifo = False


@register
@dataclass(frozen=True)
class Spikes(DelayLaw):
    """``spikes:base,max,p``: ``base`` steps; with probability ``p`` a spike uniform on base+1 … max steps."""

    name = "spikes"
    base: int
    max: int
    p: float

    def validate(self) -> None:  # noqa: D102
        _steps(self.base, "base")
        check(self.max > self.base, "max", f"must be > base = {self.base}, got {self.max}")
        _probability(self.p, "p")

    def bounds(self) -> tuple[int, int]:  # noqa: D102
        return (self.base if self.p < 1 else self.base + 1, self.max if self.p > 0 else self.base)

    def draw(self, rng: np.random.Generator) -> int:  # noqa: D102
        if rng.random() < self.p:
            return int(rng.integers(self.base + 1, self.max + 1))
        return self.base


@register
@dataclass(frozen=True)
class Loss(LossLaw):
    """``loss:p``: each message lost independently with probability ``p``."""

    name = "loss"
    p: float

    def validate(self) -> None:  # noqa: D102
        _probability(self.p, "p")

    def rate(self) -> float:  # noqa: D102
        return self.p

    def sampler(self, rng: np.random.Generator) -> Callable[[], bool]:  # noqa: D102
        return lambda: bool(rng.random() < self.p)


@register
@dataclass(frozen=True)
class Burst(LossLaw):
    """``burst:p_gb,p_bg[,loss_bad][,loss_good]``: Gilbert–Elliott two-state loss, one chain per link.

    Per message: lost with probability ``loss_bad`` in the bad state (``loss_good`` in the good one), then the
    chain moves good → bad with probability ``p_gb`` and bad → good with ``p_bg``. It starts in its stationary
    distribution, so the loss rate p_gb / (p_gb + p_bg) · loss_bad + p_bg / (p_gb + p_bg) · loss_good holds
    from the first message.
    """

    name = "burst"
    p_gb: float
    p_bg: float
    loss_bad: float = 1.0
    loss_good: float = 0.0

    def validate(self) -> None:  # noqa: D102
        for name in ("p_gb", "p_bg", "loss_bad", "loss_good"):
            _probability(getattr(self, name), name)
        check(self.p_gb + self.p_bg > 0, "p_bg", "p_gb + p_bg must be > 0 (else the chain never moves)")

    def rate(self) -> float:  # noqa: D102
        pi_bad = self.p_gb / (self.p_gb + self.p_bg)
        return pi_bad * self.loss_bad + (1.0 - pi_bad) * self.loss_good

    def sampler(self, rng: np.random.Generator) -> Callable[[], bool]:  # noqa: D102
        bad = bool(rng.random() < self.p_gb / (self.p_gb + self.p_bg))

        def draw() -> bool:
            nonlocal bad
            lost = bool(rng.random() < (self.loss_bad if bad else self.loss_good))
            u = rng.random()
            bad = bool(u >= self.p_bg) if bad else bool(u < self.p_gb)
            return lost

        return draw


@register
@dataclass(frozen=True)
class Jitter(JitterLaw):
    """``jitter:ms``: extra wall-clock delay uniform on [0, ms] milliseconds (realtime runs only)."""

    name = "jitter"
    ms: float

    def validate(self) -> None:  # noqa: D102
        check(self.ms >= 0, "ms", f"must be ≥ 0 ms, got {_fmt(self.ms)}")

    def draw(self, rng: np.random.Generator) -> float:  # noqa: D102
        return float(rng.uniform(0.0, self.ms))


@dataclass(frozen=True)
class OutageLaw(Law):
    """A law that takes links down over time: a message sent on a link while it is down is lost."""

    def down(self, src: int, dst: int, t_s: float) -> bool:
        """Whether link src→dst is down for a message sent at simulated time ``t_s``."""
        raise NotImplementedError

    def named_links(self) -> frozenset[tuple[int, int]]:
        """The links the law names (empty: every link its profile is on)."""
        return frozenset()


def _links(text: str, name: str) -> frozenset[tuple[int, int]]:
    out = set()
    for item in filter(None, (t.strip() for t in text.split(";"))):
        src, arrow, dst = (x.strip() for x in item.partition("->"))
        check(bool(arrow) and src.isdigit() and dst.isdigit() and src != dst, name,
              f"expected links as SRC->DST;SRC->DST, got {item!r}")
        out.add((int(src), int(dst)))
    return frozenset(out)


@register
@dataclass(frozen=True)
class Partition(OutageLaw):
    """``partition:from=S,to=S[,links=A->B;C->D]``: the links down while from ≤ t < to (s)."""

    name: ClassVar[str] = "partition"
    keys: ClassVar[dict[str, str]] = {"from": "start_s", "to": "end_s"}
    start_s: float
    end_s: float
    links: str = ""

    def validate(self) -> None:  # noqa: D102
        check(self.start_s >= 0, "from", f"must be >= 0 s, got {_fmt(self.start_s)}")
        check(self.end_s > self.start_s, "to", f"must be after from = {_fmt(self.start_s)} s, got {_fmt(self.end_s)}")
        _links(self.links, "links")

    def named_links(self) -> frozenset[tuple[int, int]]:  # noqa: D102
        return _links(self.links, "links")

    def down(self, src: int, dst: int, t_s: float) -> bool:  # noqa: D102
        named = self.named_links()
        return self.start_s <= t_s < self.end_s and (not named or (src, dst) in named)


@dataclass(frozen=True)
class ProfileSpec:
    """A parsed delay profile for one link (or for all); ``str(spec)`` is its canonical text.

    Attributes:
        delay: the per-message delay law (steps ≥ 1).
        losses: loss laws, all drawn for every message; the message is lost if any of them says so.
        jitter: wall-clock jitter law (ms), applied in realtime runs only; None for no jitter.
        outages: outage laws (partitions); a message sent while any of them has its link down is lost.
    """

    delay: DelayLaw = NoDelay()
    losses: tuple[LossLaw, ...] = ()
    jitter: JitterLaw | None = None
    outages: tuple[OutageLaw, ...] = ()

    def __post_init__(self) -> None:
        """Check that no loss law appears twice."""
        names = [law.name for law in self.losses]
        check(len(set(names)) == len(names), FIELD, f"a loss law appears twice in {'+'.join(names)}")

    def __str__(self) -> str:
        """Canonical text: delay law, jitter law, loss laws, outage laws."""
        return "+".join(str(law) for law in (self.delay, self.jitter, *self.losses, *self.outages) if law is not None)

    def bounds(self) -> tuple[int, int]:
        """Smallest and largest delay the profile can produce (steps), e.g. to size broadcast padding."""
        return self.delay.bounds()

    @property
    def fifo(self) -> bool:
        """Whether deliveries on a link keep their sending order (Assumption 4); False for ``reorder``."""
        return self.delay.fifo

    def loss_rate(self) -> float:
        """Long-run fraction of messages lost (loss laws independent of each other)."""
        return 1.0 - math.prod(1.0 - law.rate() for law in self.losses)


class LinkSampler:
    """The draws for one directed link: a profile and the link's own Generator (and loss-law state).

    The scheduler draws per message :meth:`draw_lost`, then, for a message not lost, :meth:`draw_delay` and
    :meth:`draw_jitter_ms`, all from the one Generator, so a link's draws depend only on its own traffic.
    """

    def __init__(self, spec: ProfileSpec, rng: np.random.Generator) -> None:
        """Build the per-link state of every loss law of ``spec`` on ``rng``."""
        self.spec = spec
        self._rng = rng
        self._losses = [law.sampler(rng) for law in spec.losses]

    def draw_lost(self) -> bool:
        """Whether the next message is lost; every loss law draws (so each chain steps on every message)."""
        return any([draw() for draw in self._losses])  # a list: no short-circuit

    def draw_delay(self) -> int:
        """The next delay (steps ≥ 1), before any FIFO clamp."""
        return self.spec.delay.draw(self._rng)

    def down(self, src: int, dst: int, t_s: float) -> bool:
        """Whether an outage law has the link down at send time ``t_s`` (draws nothing)."""
        return any(law.down(src, dst, t_s) for law in self.spec.outages)

    def draw_jitter_ms(self) -> float:
        """The next wall-clock jitter (ms); 0.0 without a jitter law (and then nothing is drawn)."""
        return 0.0 if self.spec.jitter is None else self.spec.jitter.draw(self._rng)


def allowed() -> str:
    """Every registered law with its parameters, for error messages and ``--help``."""
    return "allowed: " + " | ".join(cls.usage() for cls in LAWS.values()) + ", joined with '+'"


def _parse_part(part: str, field: str) -> Law:
    name, has_args, args = (s.strip() for s in part.partition(":"))
    cls = LAWS.get(name)
    check(cls is not None, field, f"unknown law {name!r} in {part!r}; {allowed()}")
    usage = f"usage: {cls.usage()}"
    params = {f.name: f for f in dataclasses.fields(cls)}
    hints = _hints(cls)
    values: dict[str, int | float | str] = {}
    for item in args.split(",") if has_args else ():
        spelled, eq, raw = (s.strip() for s in item.partition("="))
        key = cls.keys.get(spelled, spelled)
        check(bool(eq and key and raw), field, f"{part!r}: expected KEY=VALUE, got {item.strip()!r}; {usage}")
        aliased_away = spelled not in cls.keys and spelled in cls.keys.values()  # start_s, spelled from
        check(key in params and not aliased_away, field, f"{part!r}: unknown parameter {spelled!r}; {usage}")
        check(key not in values, field, f"{part!r}: parameter {spelled!r} given twice")
        kind = hints[key]
        try:
            values[key] = kind(raw)
        except ValueError:
            message = f"{part!r}: {key}: expected {kind.__name__}, got {raw!r}; {usage}"
            raise ConfigError(field, message) from None
    missing = [cls.spelling(n) for n, f in params.items() if n not in values and f.default is dataclasses.MISSING]
    check(not missing, field, f"{part!r}: missing parameter {', '.join(missing)}; {usage}")
    try:
        return cls(**values)
    except ConfigError as exc:
        raise ConfigError(field, f"{part!r}: {exc}; {usage}") from None


def parse_profile(text: str, field: str = FIELD) -> ProfileSpec:
    """Parse ``LAW[+LOSS...][+JITTER]`` (see the module docstring) into a :class:`ProfileSpec`.

    Args:
        text: the profile, e.g. ``uniform:min=1,max=4+loss:p=0.1``.
        field: the configuration field named in errors (e.g. ``network.links.0.profile``).

    Raises:
        ConfigError: naming ``field``, the offending part and the allowed laws or the law's parameters.
    """
    check(isinstance(text, str) and bool(text.strip()), field, f"empty profile {text!r}; {allowed()}")
    delay: DelayLaw | None = None
    jitter: JitterLaw | None = None
    losses: list[LossLaw] = []
    outages: list[OutageLaw] = []
    for part in (p.strip() for p in text.split("+")):
        check(bool(part), field, f"empty part in {text!r}; {allowed()}")
        law = _parse_part(part, field)
        if isinstance(law, DelayLaw):
            check(delay is None, field, f"{part!r}: a second delay law after {delay}; one per profile")
            delay = law
        elif isinstance(law, JitterLaw):
            check(jitter is None, field, f"{part!r}: a second jitter law after {jitter}; one per profile")
            jitter = law
        elif isinstance(law, OutageLaw):
            outages.append(law)
        else:
            losses.append(law)  # type: ignore[arg-type]
    try:
        return ProfileSpec(delay or NoDelay(), tuple(losses), jitter, tuple(outages))
    except ConfigError as exc:
        raise ConfigError(field, f"{text!r}: {str(exc).split(': ', 1)[-1]}") from None
