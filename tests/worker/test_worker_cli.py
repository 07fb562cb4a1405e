"""`icgd worker` / `python -m worker`: options, defaults and refusals."""

from __future__ import annotations

import argparse

import pytest

from icgd.cli._cmd_worker import register


def _parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="icgd")
    register(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(["worker", *argv])


def test_options_and_environment_defaults(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    args = _parse("--db", "sqlite:///x.db", "--storage", str(tmp_path), "--slots", "3")
    assert (args.db, args.storage, args.slots) == ("sqlite:///x.db", str(tmp_path), 3)
    assert callable(args.run)
    monkeypatch.setenv("ICGD_DATABASE_URL", "postgresql://u@h/db")
    monkeypatch.setenv("ICGD_STORAGE_DIR", "/srv/icgd")
    monkeypatch.setenv("ICGD_WORKER_SLOTS", "4")
    args = _parse()
    assert (args.db, args.storage, args.slots) == ("postgresql://u@h/db", "/srv/icgd", 4)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--slots", "0"], "slots must be an integer >= 1"),
        (["--lease-s", "1"], "heartbeat_s (1.0) must be at most half of lease_s"),
        (["--checkpoint-every", "-1"], "checkpoint_every must be >= 0"),
    ],
)
def test_bad_settings_exit_2_with_the_reason(argv, message, tmp_path, capsys) -> None:
    args = _parse("--storage", str(tmp_path), *argv)
    assert args.run(args) == 2
    assert message in capsys.readouterr().err


def test_an_unusable_store_exits_1_with_the_fix(tmp_path, capsys) -> None:
    args = _parse("--storage", str(tmp_path), "--db", "sqlite://relative.db")
    assert args.run(args) == 1
    assert "use sqlite:///absolute/path/to/jobs.db" in capsys.readouterr().err


def test_the_value_scan_limits_come_from_the_options_or_the_services_variables(
    monkeypatch: pytest.MonkeyPatch, tmp_path
) -> None:
    from worker.__main__ import settings_from_args

    _, verify = settings_from_args(_parse("--storage", str(tmp_path)))
    assert (verify.cpu_s, verify.memory_bytes, verify.wall_s) == (None, None, None)
    monkeypatch.setenv("ICGD_PROBE_CPU_S", "12.5")
    monkeypatch.setenv("ICGD_PROBE_MEMORY_BYTES", str(3 * 2**30))
    monkeypatch.setenv("ICGD_PROBE_WALL_S", "90")
    settings, verify = settings_from_args(_parse("--storage", str(tmp_path), "--lease-s", "40"))
    assert (verify.cpu_s, verify.memory_bytes, verify.wall_s) == (12.5, 3 * 2**30, 90.0)
    assert verify.lease_s == settings.lease_s == 40.0
    _, verify = settings_from_args(_parse("--storage", str(tmp_path), "--scan-cpu-s", "7"))
    assert verify.cpu_s == 7.0  # the option beats the variable


def test_a_bad_value_scan_limit_exits_2_with_the_reason(tmp_path, capsys) -> None:
    args = _parse("--storage", str(tmp_path), "--scan-wall-s", "0")
    assert args.run(args) == 2
    assert "--scan-wall-s must be > 0" in capsys.readouterr().err
