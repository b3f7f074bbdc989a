"""The ``admap`` console command: every subcommand's --help (with an example), one real run,
the entry point declared in pyproject.toml, and no torch for the command itself."""
import json
import subprocess
import sys
import tomllib

import pytest

from admap.cli import SUBCOMMANDS, main
from tests import REPO


@pytest.mark.parametrize("name", [*SUBCOMMANDS, "bench lidar"])
def test_every_subcommand_has_help_with_an_example(name, capsys):
    assert main([*name.split(), "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"admap {name}: ")
    assert "\nexample:\n  admap " + name in out
    assert "usage: " in out
    assert "options:" in out


def test_top_level_help_lists_every_subcommand(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert all(f"\n  {name} " in out for name in SUBCOMMANDS)
    assert main(["nope"]) == 2
    assert "unknown subcommand 'nope'" in capsys.readouterr().err


def test_a_bad_option_fails_like_the_delegated_command(capsys):
    assert main(["synth", "--count", "0", "--out", "x"]) == 2
    assert "--count must be at least 1" in capsys.readouterr().err


def test_synth_writes_frames(tmp_path, capsys):
    assert main(["synth", "--out", str(tmp_path), "--seed", "3", "--count", "1", "--layout", "straight"]) == 0
    frames = json.loads((tmp_path / "ground_truth.json").read_text())["frames"]
    assert [f["id"] for f in frames] == ["synth_3_0000_straight"]
    assert frames[0]["elements"]
    assert (tmp_path / "synth_3_0000_straight" / "calibration.json").is_file()


def test_console_script_is_declared_and_imports_no_torch():
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts == {"admap": "admap.cli:main"}
    code = ("import sys; from admap.cli import main; main(['--help']); "
            "print('torch' in sys.modules, 'serve' in sys.modules)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().splitlines()[-1] == "False False"


def test_documented_scripts_are_thin_wrappers_of_the_same_command_lines():
    for script, prog in (("export/to_onnx.py", "export/to_onnx.py"), ("benchmarks/fps.py", "benchmarks/fps.py"),
                         ("benchmarks/lidar.py", "benchmarks/lidar.py")):
        res = subprocess.run([sys.executable, script, "--help"], capture_output=True, text=True, timeout=300, cwd=REPO)
        assert res.returncode == 0, res.stderr[-2000:]
        assert res.stdout.startswith(f"usage: {prog}"), res.stdout[:200]
    assert len((REPO / "export" / "to_onnx.py").read_text().splitlines()) < 20
