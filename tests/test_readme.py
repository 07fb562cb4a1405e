"""The README keeps its promises: the two set-up commands, CI calling the test command, and a
configuration reference that matches the schema."""

from pathlib import Path

from icgd.cli._cmd_config import reference_markdown

ROOT = Path(__file__).resolve().parents[1]
TEST_COMMAND = (
    'python3 -m venv .venv && .venv/bin/pip install -e ".[test]" && .venv/bin/python -m pytest'
)
MAIN_COMMAND = (
    'python3 -m venv .venv && .venv/bin/pip install -e ".[service,results]" && .venv/bin/icgd demo'
)


def test_readme_has_both_commands_and_ci_runs_the_test_one():
    readme = (ROOT / "README.md").read_text()
    assert TEST_COMMAND in readme
    assert MAIN_COMMAND in readme
    assert TEST_COMMAND in (ROOT / ".ci/run").read_text()


def test_configuration_reference_is_current():
    readme = (ROOT / "README.md").read_text()
    assert reference_markdown() in readme, "regenerate it with `icgd config reference`"
