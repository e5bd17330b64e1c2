"""Command-line tools: every entry point answers --help, bad input is one line and exit 2 (a
traceback only with --debug), bad training frames stop with one clear line or are left out
with data.skip_bad_frames, and a log file of bin/train holds plain progress lines."""

import importlib
import importlib.metadata
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from sgl_jax.cli import common
from sgl_jax.cli import train as train_cli

import helpers
from helpers import TINY_SCENE

REPO = Path(__file__).resolve().parents[1]
# The installed package's console scripts (pyproject.toml [project.scripts]).
SCRIPTS = {
    ep.name: ep.value
    for ep in importlib.metadata.distribution("sgl_jax").entry_points
    if ep.group == "console_scripts"
}
TINY_SETS = [
    *helpers.TINY_SETS,
    "train.batch_size=2",
    "train.stage2_batch_size=2",
    "train.warmup_steps=0",
    "train.log_every=1",
    "eval.batch_size=2",
]


@pytest.fixture(scope="module")
def root(tiny_scene, tmp_path_factory):
    """A copy of the tiny scene's data root (``tiny``: 64x48, 8 train and 4 test frames) with
    one truncated training frame (seq-01/frame-000004) and one truncated test frame
    (seq-02/frame-000001)."""
    root = tmp_path_factory.mktemp("data")
    shutil.copytree(tiny_scene / "tiny", root / "tiny")
    for frame in ("seq-01/frame-000004", "seq-02/frame-000001"):
        path = root / "tiny" / f"{frame}.color.png"
        path.write_bytes(path.read_bytes()[:200])
    return root


def _train_argv(root: Path, workdir: Path, *extra: str) -> list[str]:
    argv = ["--scene", "tiny", "--data-root", str(root), "--workdir", str(workdir)]
    return argv + [a for item in TINY_SETS for a in ("--set", item)] + list(extra)


def test_console_scripts_are_the_bin_tools_and_answer_help(capsys):
    names = {"sgl-train", "sgl-eval", "sgl-check-data", "sgl-make-scene", "sgl-import-colmap"}
    assert names <= set(SCRIPTS)
    for script, target in SCRIPTS.items():
        module_name, function = target.split(":")
        module = importlib.import_module(module_name)
        # bin/NAME wraps the same main as sgl-NAME.
        wrapper = (REPO / "bin" / script.removeprefix("sgl-")).read_text()
        assert f"{module_name}.{function}()" in wrapper
        with pytest.raises(SystemExit) as exit_info:
            getattr(module, function)(["--help"])
        assert exit_info.value.code == 0
        out = capsys.readouterr().out
        assert out.startswith("usage:"), script
        if script in names:
            assert "--debug" in out, script
        if script == "sgl-import-colmap":
            assert "(default 8)" in out


def test_errors_are_one_line_and_exit_2_and_debug_shows_the_traceback(capsys):
    def bad():
        raise FileNotFoundError(2, "No such file or directory", "/nowhere/x")

    assert common.run("tool", bad, debug=False) == 2
    err = capsys.readouterr().err
    assert err == "tool: error: /nowhere/x: No such file or directory\n"
    assert common.run("tool", bad, debug=True) == 2
    assert "Traceback" in capsys.readouterr().err

    def key():
        raise KeyError("unknown config key 'x'")

    assert common.run("tool", key, debug=False) == 2
    assert capsys.readouterr().err == "tool: error: unknown config key 'x'\n"

    def broken():
        raise RuntimeError("boom")

    assert common.run("tool", broken, debug=False) == 1
    err = capsys.readouterr().err
    assert "RuntimeError: boom" in err and "--debug" in err and "Traceback" not in err
    assert common.run("tool", lambda: 0, debug=False) == 0


def test_unwritable_workdir_and_bad_override_are_clear_messages(root, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    # The workdir is checked first, before any scene is opened or rendered.
    nowhere = tmp_path / "no-data"
    assert train_cli.main(_train_argv(nowhere, blocker / "run")) == 2
    err = capsys.readouterr().err
    assert err.startswith("train: error: cannot write to the workdir") and str(blocker) in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert train_cli.main(_train_argv(root, tmp_path / "run", "--set", "train.nope=1")) == 2
    assert "unknown config key 'train.nope'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        train_cli.main(_train_argv(root, tmp_path / "run", "--eval-every", "-1"))
    assert exit_info.value.code == 2


def test_eval_flags_map_to_the_config(root, tmp_path):
    args = train_cli.parse_args(_train_argv(root, tmp_path, "--eval-every", "5"))
    assert args.overrides[-1] == "train.eval_every=5"
    args = train_cli.parse_args(_train_argv(root, tmp_path, "--eval-frames", "3"))
    assert args.overrides[-1] == "train.eval_frames=3"


def test_bad_training_frame_is_one_line_without_the_option(root, tmp_path, capsys):
    assert train_cli.main(_train_argv(root, tmp_path / "run")) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert "frame-000004.color.png: truncated PNG" in err
    assert f"bin/check-data --scene tiny --data-root {root}" in err
    assert "--set data.skip_bad_frames=true" in err


@pytest.mark.slow
def test_bin_train_log_file_skips_bad_frames_and_has_no_carriage_returns(root, tmp_path):
    """bin/train > log 2>&1 with data.skip_bad_frames: the truncated training and test frames
    are left out and named, training goes on, the log has plain progress lines and not one
    tqdm redraw."""
    log = tmp_path / "log"
    argv = _train_argv(root, tmp_path / "run", "--set", "data.skip_bad_frames=true")
    argv += ["--set", "train.stage1_steps=4", "--set", "train.stage2_steps=0"]
    with log.open("w") as file:
        result = subprocess.run(
            [sys.executable, str(REPO / "bin" / "train"), *argv],
            stdout=file,
            stderr=subprocess.STDOUT,
            timeout=900,
        )
    text = log.read_text()
    assert result.returncode == 0, text
    assert "\r" not in text
    assert "stage 1: 4/4 step (100%)" in text
    assert "leaving out bad frame seq-01/frame-000004" in text and "truncated PNG" in text
    assert f"left out 1 bad frame(s) of {TINY_SCENE.train_frames}" in text
    assert "1 bad test frame(s) left out" in text and "seq-02/frame-000001" in text
    evaluation = json.loads((tmp_path / "run" / "eval_test.json").read_text())
    assert evaluation["summary"]["frames"] == TINY_SCENE.test_frames - 1
    assert [s["name"] for s in evaluation["skipped"]] == ["seq-02/frame-000001"]
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").open()]
    assert [r["step"] for r in rows if r.get("event", "train") == "train"] == [1, 2, 3, 4]
