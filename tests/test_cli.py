"""The command line's help says what a user can type: the choices, the defaults, the arguments, in plain text."""

from __future__ import annotations

import argparse

import pytest

from orchestrator.__main__ import _parser
from orchestrator.scenarios import CONTROLLERS, scenario_names

pytestmark = pytest.mark.unit


@pytest.fixture(autouse=True)
def _wide(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "1000")  # argparse wraps at the terminal's width, and breaks words at hyphens


def _help(*command: str) -> str:
    parser = _parser()
    for name in command:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[name]
    return " ".join(parser.format_help().split())


def test_the_top_level_help_says_compare_runs_every_default_controller() -> None:
    assert f"run several controllers ({', '.join(CONTROLLERS)})" in _help()


@pytest.mark.parametrize("command", ["up", "compare", "stress", "bench"])
def test_scenario_lists_the_scenarios_generated_formations_and_the_default(command: str) -> None:
    text = _help(command)
    assert f"one of {', '.join(scenario_names())};" in text
    assert "gen:SHAPE:N" in text and "(default: paper)" in text


@pytest.mark.parametrize(("command", "option"), [("up", "--controller"), ("compare", "--controllers"),
                                                 ("stress", "--controllers")])
def test_controller_options_list_the_presets(command: str, option: str) -> None:
    text = _help(command)
    assert option in text and ", ".join(CONTROLLERS) in text


@pytest.mark.parametrize("command", ["up", "compare"])
def test_delay_profile_says_that_loss_jitter_and_partitions_compose(command: str) -> None:
    text = _help(command)
    assert "LAW[+PART...]" in text and "LAW[+LOSS]" not in text
    for part in ("loss:p=P", "jitter:ms=M", "partition:from=S,to=S"):
        assert part in text


def test_up_names_its_px4_and_ready_timeout_options() -> None:
    text = _help("up")
    assert "--px4-sitl DIR" in text and "--ready-timeout S" in text


def test_report_says_what_run_dir_is() -> None:
    assert "RUN_DIR a run folder (the one up wrote, with manifest.json), or a compare folder" in _help("report")


@pytest.mark.parametrize("command", ["stress", "bench", "soak"])
def test_descriptions_are_plain_text_with_their_bullets_on_their_own_lines(command: str) -> None:
    parser = _parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    text = sub.choices[command].format_help()
    assert "``" not in text and ":func:" not in text
    if command == "bench":
        assert "\n- solver: OCP instances" in text and "\n- scaling (only with --scaling" in text
