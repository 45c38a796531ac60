"""--on-exit: the policy's syntax and the supervisor's decisions, without processes."""

from __future__ import annotations

import pytest

from common.config import ConfigError
from orchestrator.processes.supervision import RestartPolicy, Supervisor, parse_on_exit

pytestmark = pytest.mark.unit


def test_the_policy_syntax() -> None:
    assert parse_on_exit("stop").restart == frozenset()
    assert parse_on_exit("restart").restart == {"agent"}
    assert parse_on_exit("agent=restart,network=stop", 5, 30.0) == RestartPolicy(frozenset({"agent"}), 5, 30.0)
    for bad, says in (("plant=restart", "only agents can be restarted"), ("agent=maybe", "expected stop"),
                      ("drone=stop", "is not agent"), ("sometimes", "expected stop")):
        with pytest.raises(ConfigError, match=says):
            parse_on_exit(bad)
    with pytest.raises(ConfigError, match="--max-restarts"):
        parse_on_exit("restart", 0)


def test_a_process_is_restarted_until_it_dies_too_often_within_the_window() -> None:
    sup = Supervisor(parse_on_exit("restart", max_restarts=2, window_s=10.0))
    assert sup.on_death("network", 0, 1, 5, 1.0) == "network 0 exited with code 1"  # not restartable
    assert sup.on_death("agent", 3, -9, 10, 1.0) is None
    assert sup.waiting() == [("agent", 3)]
    sup.on_ready("agent", 3, 1.4)
    assert sup.waiting() == [] and sup.restarts[0].downtime_s == pytest.approx(0.4)
    assert sup.on_death("agent", 3, -9, 20, 5.0) is None
    refused = sup.on_death("agent", 3, -9, 30, 9.0)
    assert refused is not None and "keeps dying" in refused and "--max-restarts 2" in refused
    assert sup.on_death("agent", 3, -9, 90, 30.0) is None  # the earlier deaths have left the window
    assert sup.on_death("agent", 4, -9, 90, 30.0) is None  # another process has its own count
