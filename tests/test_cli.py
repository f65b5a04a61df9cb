"""The command line: version, info, --json, and user errors as one line + exit 2."""

import json

from _cli import run_cli as run

from microcal.cli import STAGES, main


def test_version():
    r = run("--version")
    assert r.returncode == 0 and r.stdout.startswith("microcal ")


def test_info_json_is_one_object():
    r = run("info", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["targets"]["stepped-field"]["markers"] == 633


def test_unknown_command_is_usage_error():
    r = run("no-such-command")
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_user_error_is_one_line(tmp_path, capsys):
    from microcal.cli import app

    # a command that raises a MicrocalError must print one line and return 2
    from microcal.errors import InputError

    @app.command("_raise-for-test", hidden=True)
    def _boom():
        raise InputError(f"{tmp_path}/x.png: image file not found")

    code = main(["_raise-for-test"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.strip().count("\n") == 0 and "image file not found" in err and "Traceback" not in err


def test_every_stage_registered():
    from microcal import cli

    assert set(cli.COMMANDS) == set(STAGES), "the command table and the help order differ"
    names = {c.name for c in cli.app.registered_commands} | {g.name for g in cli.app.registered_groups}
    for stage in ("init", "detect", "correspond", "calibrate", "convert", "inspect", "study", "report", "demo"):
        assert any(n == stage or (n or "").startswith(stage) for n in names), f"no command for {stage}"
    for group in ("simulate", "target", "telecentric"):
        assert group in names, f"no command group {group}"
