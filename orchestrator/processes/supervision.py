"""What the orchestrator does when a process of the run dies before the end: stop the run, or start it again.

``up --on-exit stop`` (the default) ends the run with exit 3 at the first death: right for a reproduction.
``--on-exit restart`` (or ``agent=restart``) starts a dead agent again at once; it fetches its slice with a
``rejoin`` entry (the seq its plans go on from, so its neighbours take them as newer), the plant hands it the
current state, and it rejoins through the start-up rule (its first plan from the measured state, once every
in-neighbour's plan has come). Only agents can be restarted: the plant holds the physics and the network the
messages in flight, and neither can be rebuilt from outside. A process that dies more than ``max_restarts``
times within ``window_s`` seconds stops the run, named.

Pure bookkeeping, no processes: :class:`Supervisor` decides and keeps the record that goes into
``recording.json`` and ``metrics.json`` (``faults.restarts``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from common.config import ConfigError, check

POLICIES = ("stop", "restart")
RESTARTABLE = ("agent",)


@dataclass(frozen=True)
class RestartPolicy:
    """Which roles are started again, and how often before the run gives up.

    Attributes:
        restart: roles whose dead processes are started again (only ``agent`` can be).
        max_restarts: restarts of one process allowed within ``window_s``; one more stops the run.
        window_s: the window of ``max_restarts`` (s of wall time).
    """

    restart: frozenset[str] = frozenset()
    max_restarts: int = 3
    window_s: float = 60.0

    def __post_init__(self) -> None:
        check(self.max_restarts >= 1, "--max-restarts", f"must be >= 1, got {self.max_restarts}")
        check(self.window_s > 0, "--restart-window", f"must be positive, got {self.window_s}")


def parse_on_exit(text: str, max_restarts: int = 3, window_s: float = 60.0) -> RestartPolicy:
    """``stop``, ``restart`` (every restartable role) or ``ROLE=POLICY,...``.

    Raises:
        ConfigError: naming ``--on-exit``.
    """
    text = text.strip()
    if text in POLICIES:
        roles = frozenset(RESTARTABLE) if text == "restart" else frozenset()
        return RestartPolicy(roles, max_restarts, window_s)
    roles = set()
    for item in filter(None, (t.strip() for t in text.split(","))):
        role, eq, policy = (x.strip() for x in item.partition("="))
        if not eq or policy not in POLICIES:
            raise ConfigError("--on-exit", f"{item!r}: expected stop, restart or ROLE=stop|restart")
        if role not in ("agent", "network", "plant"):
            raise ConfigError("--on-exit", f"{item!r}: {role!r} is not agent, network or plant")
        if policy == "restart":
            if role not in RESTARTABLE:
                raise ConfigError("--on-exit", f"{item!r}: only agents can be restarted (the {role} holds state "
                                               "that cannot be rebuilt from outside)")
            roles.add(role)
    return RestartPolicy(frozenset(roles), max_restarts, window_s)


@dataclass
class Restart:
    """One death and what followed.

    Attributes:
        role: the process's role. id: its id.
        exit_code: how it died.
        died_step: the last step recorded when its death was seen.
        died_s: wall time of the death, from the start of the run (s).
        back_s: wall time the new process said ready (None: it never did).
    """

    role: str
    id: int
    exit_code: int | None
    died_step: int
    died_s: float
    back_s: float | None = None

    @property
    def downtime_s(self) -> float | None:
        """From the death to the new process's ready (s)."""
        return None if self.back_s is None else self.back_s - self.died_s

    def to_dict(self) -> dict[str, Any]:
        """For ``recording.json``."""
        return {"role": self.role, "id": self.id, "exit_code": self.exit_code, "died_step": self.died_step,
                "died_s": self.died_s, "back_s": self.back_s, "downtime_s": self.downtime_s}


@dataclass
class Supervisor:
    """Decides, death by death, whether the run goes on; keeps every restart."""

    policy: RestartPolicy
    restarts: list[Restart] = field(default_factory=list)

    def on_death(self, role: str, id_: int, exit_code: int | None, step: int, now_s: float) -> str | None:
        """A process died: None to start it again (recorded), else why the run must stop."""
        if role not in self.policy.restart:
            return f"{role} {id_} exited with code {exit_code}"
        window = self.policy.window_s
        recent = [r for r in self.restarts if (r.role, r.id) == (role, id_) and now_s - r.died_s <= window]
        if len(recent) >= self.policy.max_restarts:
            return (f"{role} {id_} keeps dying: exit code {exit_code}, its {len(recent) + 1}th death within "
                    f"{self.policy.window_s:g} s (--max-restarts {self.policy.max_restarts})")
        self.restarts.append(Restart(role, id_, exit_code, step, now_s))
        return None

    def on_ready(self, role: str, id_: int, now_s: float) -> None:
        """The restarted process said ready."""
        for r in reversed(self.restarts):
            if (r.role, r.id) == (role, id_) and r.back_s is None:
                r.back_s = now_s
                return

    def waiting(self) -> list[tuple[str, int]]:
        """Restarted processes that have not said ready yet."""
        return [(r.role, r.id) for r in self.restarts if r.back_s is None]


__all__ = ["Restart", "RestartPolicy", "Supervisor", "parse_on_exit"]
