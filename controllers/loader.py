"""Finding the controller a scenario names: a built-in, ``module:Class``, or an entry point.

``[controllers.NAME] kind = ...`` is one of :data:`BUILTIN`, an import path ``"mypkg.ctrl:MyController"`` (the
module must be importable where the agent process runs: installed, or on ``PYTHONPATH``), or the name of an entry
point of the group :data:`ENTRY_POINT_GROUP` that an installed package declares. The scenario is checked when it
is loaded (exit 2 naming ``controllers.NAME.kind`` and the import error); every agent process imports the same
way from its slice.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import TYPE_CHECKING, Any

from common.config import ConfigError, build

if TYPE_CHECKING:
    from agents.config import AgentConfig
    from controllers.api import Context, Controller

BUILTIN = {"edmpc": "agents.agent:Agent", "consensus": "controllers.consensus:Consensus"}
ENTRY_POINT_GROUP = "edmpc_sil.controllers"


def _import(target: str, kind: str, field: str) -> Any:
    module, _, attr = target.partition(":")
    try:
        obj: Any = importlib.import_module(module)
        for part in attr.split("."):
            obj = getattr(obj, part)
    except Exception as exc:  # a user's module may raise anything on import: say which and why
        raise ConfigError(field, f"cannot import {kind!r}: {type(exc).__name__}: {exc}") from None
    return obj


def load_kind(kind: str, field: str = "kind") -> type[Controller]:
    """The controller class ``kind`` names; :class:`ConfigError` naming ``field`` if it cannot be had."""
    from controllers.api import Controller

    target = BUILTIN.get(kind, kind)
    if ":" in target:
        module, _, attr = target.partition(":")
        if not module or not attr:
            raise ConfigError(field, f"{kind!r} is not 'package.module:Class'")
        obj = _import(target, kind, field)
    else:
        found = list(entry_points(group=ENTRY_POINT_GROUP, name=kind))
        if not found:
            raise ConfigError(field, f"{kind!r} is none of {', '.join(BUILTIN)}, no 'package.module:Class' and no "
                              f"entry point of group {ENTRY_POINT_GROUP!r} (is its package installed?)")
        try:
            obj = found[0].load()
        except Exception as exc:  # as above: the import error, named
            raise ConfigError(field, f"cannot import entry point {kind!r} ({found[0].value}): "
                              f"{type(exc).__name__}: {exc}") from None
    if not (isinstance(obj, type) and issubclass(obj, Controller)):
        raise ConfigError(field, f"{kind!r} is {obj!r}, not a subclass of controllers.Controller")
    return obj


def check_preset(kind: str, params: dict[str, Any], section: str) -> None:
    """Import a preset's controller and check its ``params`` against the controller's ``Params`` (exit 2)."""
    cls = load_kind(kind, f"{section}.kind")
    if cls.Params is not None:
        build(cls.Params, dict(params), f"{section}.params")


def context_of(cfg: AgentConfig) -> Context:
    """The context a controller is built from: the controller-independent part of the agent's slice."""
    from controllers.api import Context

    return Context(id=cfg.id, name=cfg.controller, dt_s=cfg.dt_s, airframe=cfg.airframe,
                   initial_state=cfg.initial_state, offset_m=cfg.offset_m, in_neighbours=cfg.in_neighbours,
                   out_neighbours=cfg.out_neighbours, leader_path=cfg.leader_path,
                   silent_after_s=cfg.silent_after_s, params=cfg.params, safety_in=cfg.safety_in,
                   safety_out=cfg.safety_out, flown_by_autopilot=cfg.flown_by_autopilot,
                   sensing_radius_m=cfg.sensing.radius_m if cfg.sensing is not None else 0.0)


def make_controller(cfg: AgentConfig) -> Controller:
    """Agent ``cfg.id``'s controller. EDMPC (``kind = "edmpc"``) takes its whole typed slice (the OCP, trigger,
    broadcast and reference settings of its preset); any other controller its :class:`Context`."""
    cls = load_kind(cfg.kind, "agent.kind")
    if cfg.kind == "edmpc":
        return cls(cfg)  # type: ignore[arg-type]
    try:
        return cls(context_of(cfg))
    except ConfigError:
        raise
    except Exception as exc:
        from controllers.api import ControllerError

        raise ControllerError(f"controller {cfg.controller!r} ({cfg.kind}) of agent {cfg.id} could not be built: "
                              f"{type(exc).__name__}: {exc}") from exc
