import subprocess
import sys

from click.testing import CliRunner

from conftest import SHAPENET
from shapegen_data.cli import main

COMMANDS = ["build", "render", "verify", "inspect", "split", "metrics", "floor", "train",
            "eval", "report", "export", "demo"]


def test_help_lists_every_command():
    r = CliRunner().invoke(main, ["--help"])
    assert r.exit_code == 0
    for c in COMMANDS:
        assert f"  {c} " in r.output
    for c in COMMANDS:
        sub = CliRunner().invoke(main, [c, "--help"])
        assert sub.exit_code == 0 and "Usage:" in sub.output


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "shapegen_data.cli", "--help"],
                         capture_output=True, text=True)
    assert out.returncode == 0 and "split" in out.stdout


def test_bad_root_exits_2_with_one_line(tmp_path):
    r = CliRunner().invoke(main, ["split", str(tmp_path / "missing"), "--source", "shapenet",
                                  "--preset", "shapenet-13-42", "--out", str(tmp_path / "s.json")])
    assert r.exit_code == 2
    lines = [l for l in r.output.splitlines() if l.strip()]
    assert len(lines) == 1 and str(tmp_path / "missing") in lines[0]


def test_wrong_layout_exits_2(tmp_path):
    r = CliRunner().invoke(main, ["split", str(SHAPENET), "--source", "abc", "--preset",
                                  "abc-30k", "--out", str(tmp_path / "s.json")])
    assert r.exit_code == 2 and "not an ABC tree" in r.output
