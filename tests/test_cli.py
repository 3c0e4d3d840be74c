import json
import subprocess
import sys

import click
import pytest
from click.testing import CliRunner

from conftest import SHAPENET, fixture_path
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
    r = CliRunner().invoke(main, ["split", str(fixture_path(SHAPENET)), "--source", "abc", "--preset",
                                  "abc-30k", "--out", str(tmp_path / "s.json")])
    assert r.exit_code == 2 and "not an ABC tree" in r.output


# --------------------------------------------------------------------------- options
def _options(cmd):
    return {p.name: p for p in cmd.params if isinstance(p, click.Option)}


def test_config_options_are_made_from_the_dataclass_fields():
    """One home per default: every option of build, render and train that sets a config value
    has its field's default (choices as their text) and the field's doc as its help, and
    every option of those commands has a help text."""
    import dataclasses

    from shapegen_data.config import BUILD_OPTIONS, BuildConfig, setting_default, setting_field
    from shapegen_data.sdfnet.config import TrainConfig

    train = main.commands["train"].commands
    commands = {"build": main.commands["build"], "render": main.commands["render"],
                "train estimator": train["estimator"], "train sdfnet": train["sdfnet"]}
    made = 0
    for label, cmd in commands.items():
        opts = _options(cmd)
        for name, opt in opts.items():
            assert opt.help, f"{label} --{name} has no help text"
            if label.startswith("train"):
                fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
                f = fields.get(name) if name not in ("renders", "preset") else None
            else:
                f = setting_field(BuildConfig, BUILD_OPTIONS[name])[0] \
                    if name in BUILD_OPTIONS else None
            if f is None:
                continue
            made += 1
            want = setting_default(f)
            assert opt.default == (str(want) if f.metadata.get("choices") else want), \
                (label, name)
            assert opt.show_default
            doc = f.metadata["doc"]
            assert opt.help.lower().startswith(doc[:30].lower()), (label, name)
    assert made >= len(BUILD_OPTIONS) + 2 + 2 * 16
    # the train command line's --workers is TrainConfig's (they had two defaults, 2 and 0)
    assert _options(train["sdfnet"])["workers"].default == TrainConfig().workers == 2


def test_a_build_option_reaches_its_config_field_before_any_work(tmp_path):
    """--watertight-offset lands on geometry.offset and is validated there, as a preset
    value: a bad one is exit 2 naming the key, and nothing is written."""
    r = CliRunner().invoke(main, ["build", str(SHAPENET), "--out", str(tmp_path / "o"),
                                  "--watertight-offset", "1.0"])
    assert r.exit_code == 2 and "geometry.offset" in r.output and "out of range" in r.output
    r = CliRunner().invoke(main, ["build", str(SHAPENET), "--out", str(tmp_path / "o"),
                                  "--profile", "paper", "--pose-mode", "uniform"])
    assert r.exit_code == 2 and "contradicts --profile paper" in r.output, r.output
    assert not (tmp_path / "o").exists()


def test_train_options_left_out_keep_the_presets_values(tmp_path):
    """A train option not given on the command line leaves the preset's value (or
    TrainConfig's default) in place, though the option shows that default; one given wins."""
    pytest.importorskip("torch")
    from shapegen_data.sdfnet.checkpoint import load_checkpoint
    from synthetic import SyntheticDataset

    ds = SyntheticDataset(2, views=2, resolution=32, sdf_points=500).write(tmp_path / "ds")
    run = tmp_path / "run"
    r = CliRunner().invoke(main, ["train", "sdfnet", str(ds), "--renders", "basic", "--out",
                                  str(run), "--preset", "small", "--steps", "1", "--input",
                                  "gt", "--image-size", "32", "--points", "64", "--workers",
                                  "0", "--device", "cpu", "--val-every", "0"])
    assert r.exit_code == 0, r.output
    cfg = load_checkpoint(run)["config"]
    assert cfg["batch_size"] == 8 and cfg["val_objects"] == 64  # the preset's
    assert cfg["steps"] == 1 and cfg["workers"] == 0 and cfg["val_every"] == 0  # given
    assert cfg["lr"] == 1e-4 and cfg["coords"] == "3dof"  # TrainConfig's


# --------------------------------------------------------------------------- start-up
#: What no command should load before it runs (the issue's list), and what `metrics`
#: needs not: the readers' h5py, the plots' matplotlib, the trainer's torch, Blender.
HEAVY = ("numpy", "h5py", "torch", "bpy", "trimesh")
NOT_FOR_METRICS = ("h5py", "matplotlib", "torch", "bpy", "skimage", "fast_simplification")


def _loaded_after(code: str, tops, cwd=None) -> list[str]:
    """Run ``code`` in a fresh interpreter; -> the modules of ``tops`` it left loaded."""
    probe = (code + "\nimport json, sys\n"
             f"print(json.dumps(sorted(m for m in sys.modules "
             f"if m.split('.')[0] in {tuple(tops)!r})))")
    p = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=cwd)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_cli_starts_without_numpy_h5py_torch_bpy_trimesh():
    """Importing the CLI (and the config it validates options with), --help, --version and
    every command's --help load none of them (each command imports its modules when it
    runs)."""
    helps = [["--help"], ["--version"], ["train", "estimator", "--help"],
             ["train", "sdfnet", "--help"]] + [[c, "--help"] for c in COMMANDS]
    code = ("from click.testing import CliRunner\n"
            "from shapegen_data.cli import main\n"
            f"for args in {helps!r}:\n"
            "    r = CliRunner().invoke(main, args)\n"
            "    assert r.exit_code == 0 and r.output, (args, r.output)\n")
    assert _loaded_after("import shapegen_data.cli, shapegen_data.config", HEAVY) == []
    assert _loaded_after(code, HEAVY) == []


OCTAHEDRON = """v 0.5 0 0\nv -0.5 0 0\nv 0 0.5 0\nv 0 -0.5 0\nv 0 0 0.5\nv 0 0 -0.5
f 1 3 5\nf 3 2 5\nf 2 4 5\nf 4 1 5\nf 3 1 6\nf 2 3 6\nf 4 2 6\nf 1 4 6
"""


def test_metrics_loads_only_what_scoring_needs(tmp_path):
    (tmp_path / "a.obj").write_text(OCTAHEDRON)
    (tmp_path / "b.obj").write_text(OCTAHEDRON.replace("0.5", "0.45"))
    code = ("from click.testing import CliRunner\n"
            "from shapegen_data.cli import main\n"
            "r = CliRunner().invoke(main, ['metrics', 'a.obj', 'b.obj', '--convention', "
            "'occnet', '--pred-points', '500', '--gt-points', '500', '--iou-points', '500', "
            "'--json'])\n"
            "assert r.exit_code == 0, r.output\n"
            "import json; s = json.loads(r.output); assert 0 < s['iou'] < 1, s\n")
    assert _loaded_after(code, NOT_FOR_METRICS, cwd=tmp_path) == []


# --------------------------------------------------------------------------- messages
def test_inspect_uid_prints_text_unless_json(tmp_path):
    from synthetic import SyntheticDataset
    ds = SyntheticDataset(2, views=2, resolution=16, sdf_points=1000).write(tmp_path / "ds")
    r = CliRunner().invoke(main, ["inspect", str(ds), "--uid", "box001"])
    assert r.exit_code == 0, r.output
    with pytest.raises(ValueError):
        json.loads(r.output)
    lines = r.output.splitlines()
    assert lines[0] == f"{ds}: object box001"
    rows = {tuple(line.split(None, 1)) for line in lines if line.startswith("  ")}
    assert ("sdf_points", "1000 x 3") in rows and ("rgb", "2 x 16 x 16 x 3") in rows
    assert ("split", "train") in rows and ("category", "03001627") in rows
    assert "render set basic (renders/basic/shard-00000.h5):" in lines
    assert lines[-1] == "failures: none"

    r = CliRunner().invoke(main, ["inspect", str(ds), "--uid", "box001", "--json"])
    assert r.exit_code == 0
    detail = json.loads(r.output)
    assert detail["geometry"]["sdf_points"] == [1000, 3]
    assert detail["renders"]["basic"]["rgb"] == [2, 16, 16, 3]


@pytest.mark.slow
def test_summary_names_failures_jsonl_only_when_it_has_lines(tmp_path):
    """A build with no failure ends without naming failures.jsonl; one with a failure
    names it, with its count."""
    root, out = tmp_path / "root", tmp_path / "out"
    (root / "shapes").mkdir(parents=True)
    (root / "shapes" / "octahedron.obj").write_text(OCTAHEDRON)
    args = ["build", str(root), "--source", "folder", "--out", str(out), "--stages",
            "geometry", "--sdf-points", "500", "--surface-points", "500", "--iou-points",
            "500", "--grid-resolution", "32", "--workers", "1"]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    assert (out / "failures.jsonl").read_text() == ""
    assert "failures.jsonl" not in r.output and r.output.splitlines()[-1].startswith("dataset:")

    (root / "shapes" / "points.obj").write_text("v 0 0 0\nv 1 0 0\n")  # no faces
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 1
    assert len((out / "failures.jsonl").read_text().splitlines()) == 1
    assert r.output.splitlines()[-1].endswith(
        f"; 1 failure(s) listed in {out / 'failures.jsonl'}")


def test_output_into_a_closed_pipe_ends_quietly(tmp_path):
    """`shapegen inspect ... | head` : the reader closing the pipe is no failure of ours, so
    no "failed: BrokenPipeError" line and no traceback at exit, and exit status 0."""
    from synthetic import SyntheticDataset
    ds = SyntheticDataset(1, views=1, resolution=8, sdf_points=100).write(tmp_path / "ds")
    for args in (["inspect", str(ds), "--uid", "box000"], ["inspect", str(ds), "--index"]):
        p = subprocess.Popen([sys.executable, "-m", "shapegen_data.cli", *args],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        p.stdout.close()  # before the child has started: its first write meets a closed pipe
        err = p.stderr.read().decode()
        assert p.wait() == 0, err
        assert "BrokenPipe" not in err and "Traceback" not in err, err
