"""``bin/train`` / ``sgl-train``: train SGL on one scene, then evaluate its test split.

Owns what only the command line needs: scene names and their preset family, the run's config
(preset or saved config, ``--set`` overrides, ``--steps``), the bad-frame policy at the door
(one clear line, or frames left out with ``data.skip_bad_frames``) and the final summary.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import Any

import jax

from sgl_jax import checkpoint, data, model, train
from sgl_jax import config as config_lib
from sgl_jax import sharding as sharding_lib
from sgl_jax.cli import common
from sgl_jax.config import Config, DataConfig
from sgl_jax.data import synthetic
from sgl_jax.data.pgt import add_poses_argument, apply_pose_override
from sgl_jax.data.records import DataError

SEVEN_SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
CAMBRIDGE = ("KingsCollege", "OldHospital", "ShopFacade", "StMarysChurch", "GreatCourt", "Street")
SYNTHETIC_SCENE = "synthetic"
SKIP_OPTION = "--set data.skip_bad_frames=true"

USAGE = """\
  bin/train --scene NAME [--data-root DIR] [--workdir DIR] [--preset cpu|paper] [--steps N]
            [--resume] [--set key=value ...] [--poses gt | pgt FILE [FILE ...]] [--no-eval]
            [--eval-every N] [--eval-frames M] [--debug]"""


def scale_steps(config: Config, steps: int) -> Config:
    """``config`` with ``steps`` total steps split between the stages in the preset's ratio."""
    if steps < 1:
        raise ValueError(f"--steps must be positive, got {steps}")
    s1, s2 = config.train.stage1_steps, config.train.stage2_steps
    stage1 = round(steps * s1 / (s1 + s2)) if s1 + s2 else steps
    train_cfg = dataclasses.replace(config.train, stage1_steps=stage1, stage2_steps=steps - stage1)
    return dataclasses.replace(config, train=train_cfg)


def prepare_scene(
    name: str,
    data_root: str | Path | None,
    progress: bool = True,
    config: DataConfig | None = None,
) -> Any:
    """Opens scene ``name``; ``synthetic`` is rendered first (small preset) if it is absent.

    ``config``: the run's data options that shape how frames load (7-Scenes calibration,
    Cambridge image size; :func:`open_run` passes the preset's).
    Files that are bad already when the scene opens (poses, split lists) are skipped and kept
    in ``scene.bad_frames``; :func:`check_bad_frames` decides what happens to them.
    """
    if name == SYNTHETIC_SCENE:
        folder = data.data_root(data_root) / SYNTHETIC_SCENE
        if not (folder / "TrainSplit.txt").exists():
            print(f"writing the synthetic scene to {folder}")
            synthetic.make_scene(folder, "small", seed=0, progress=progress)
        return data.open_scene(str(folder.absolute()), config=config, skip_bad_frames=True)
    return data.open_scene(name, data_root, config=config, skip_bad_frames=True)


def dataset_of(name: str, scene: Any) -> str:
    """The preset family of a scene: by name for the known scenes, else by its layout.

    DSAC*/ACE and COLMAP scenes take the 7-Scenes preset when their training frames carry
    dense depth (an RGB-D capture) and the Cambridge one otherwise (SfM points only).
    """
    if name == SYNTHETIC_SCENE:
        return "synthetic"
    if name in SEVEN_SCENES:
        return "7scenes"
    if name in CAMBRIDGE:
        return "cambridge"
    if scene.layout in ("dsac", "colmap"):
        return "7scenes" if scene.split("train").has_depth else "cambridge"
    return scene.layout


def run_config(
    dataset: str,
    workdir: Path,
    *,
    preset: str,
    steps: int | None,
    resume: bool,
    overrides: tuple[str, ...] = (),
) -> Config:
    """The run's Config: the saved one when resuming a workdir that has it, else the preset;
    then ``overrides`` (``key=value``) and ``steps``. A resumed run's stage lengths are then
    settled by :func:`sgl_jax.train.resume_stages` against its checkpoint."""
    saved = workdir / checkpoint.RUN_CONFIG_FILE
    if resume and saved.exists():
        config = config_lib.load_json(Config, saved)
    else:
        config = config_lib.load_preset(dataset, preset)
    config = config_lib.override(config, list(overrides))
    return scale_steps(config, steps) if steps is not None else config


def open_run(
    name: str,
    data_root: str | Path | None,
    workdir: Path,
    *,
    preset: str,
    steps: int | None,
    resume: bool,
    overrides: tuple[str, ...] = (),
    progress: bool = True,
) -> tuple[Any, Config]:
    """(Scene, Config) of a run: the scene is opened once to pick the preset
    (:func:`dataset_of`, :func:`run_config`), then again with the run's data options, which
    shape how its frames load (7-Scenes calibration, Cambridge image size)."""
    config = run_config(
        dataset_of(name, prepare_scene(name, data_root, progress=progress)),
        workdir,
        preset=preset,
        steps=steps,
        resume=resume,
        overrides=overrides,
    )
    return prepare_scene(name, data_root, progress=progress, config=config.data), config


def bad_frame_message(error: DataError, scene: str, data_root: str | None) -> str:
    """One line: the file, what is wrong, the tool that lists all problems, the skip option."""
    root = f" --data-root {data_root}" if data_root else ""
    return (
        f"bad frame {error.path}: {error.problem}. `bin/check-data --scene {scene}{root}` lists "
        f"every problem of the scene; {SKIP_OPTION} leaves bad frames out"
    )


def check_bad_frames(scene: Any, config: Config) -> None:
    """Files found bad while opening ``scene``: an error unless ``data.skip_bad_frames``, else
    counted and named on stdout."""
    if not scene.bad_frames:
        return
    if not config.data.skip_bad_frames:
        raise DataError(*scene.bad_frames[0])
    print(f"left out {len(scene.bad_frames)} bad file(s) of {scene.name} ({SKIP_OPTION}):")
    for path, problem in scene.bad_frames:
        print(f"  {path}: {problem}")


def evaluate_test_split(params: model.SGLParams, scene: Any, config: Config, workdir: Path) -> dict:
    """Evaluates the test split (``sgl_jax.evaluate``); writes ``<workdir>/eval_test.json``.

    A test frame that cannot be loaded is a failure of that frame (left out and listed under
    ``skipped`` with ``data.skip_bad_frames``); its name and problem are printed.
    """
    from sgl_jax import evaluate

    result = evaluate.evaluate_scene(
        params, scene, config, skip_bad_frames=config.data.skip_bad_frames
    )
    evaluate.write_json(result, workdir / "eval_test.json")
    evaluate.print_bad_frames(result, scene.name)
    return result["summary"]


def format_summary(summary: dict) -> str:
    """One line: median cm / deg, percent within 5 cm / 5 deg, frames and failures."""
    return (
        f"test: median {summary['median_translation_cm']:.2f} cm / "
        f"{summary['median_rotation_deg']:.2f} deg, {summary['within_5cm_5deg']:.1f}% within "
        f"5 cm / 5 deg ({summary['frames']} frames, {summary['failures']} failures)"
    )


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="train", description=__doc__.split("\n")[0], usage=USAGE.strip()
    )
    parser.add_argument("--scene", required=True, help="fire, KingsCollege, synthetic, ...")
    parser.add_argument("--data-root", default=None, help="default: $SGL_DATA, else ./data")
    parser.add_argument("--workdir", default=None, help="default: runs/SCENE")
    parser.add_argument(
        "--preset",
        choices=("cpu", "paper"),
        default=None,
        help="default: cpu on a CPU-only machine, paper with a GPU/TPU",
    )
    parser.add_argument("--steps", type=int, default=None, help="total steps, both stages")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the newest checkpoint: finished stages stay as they are, the stage it "
        "is in (or the next) takes the requested total steps",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override, e.g. train.batch_size=8",
    )
    parser.add_argument("--no-eval", action="store_true", help="skip the test evaluation")
    parser.add_argument(
        "--eval-every",
        type=int,
        default=None,
        metavar="N",
        help="also evaluate the test split every N steps into metrics.jsonl (train.eval_every)",
    )
    parser.add_argument(
        "--eval-frames",
        type=int,
        default=None,
        metavar="M",
        help="test frames of those evaluations, evenly spaced; 0: all (train.eval_frames)",
    )
    add_poses_argument(parser)
    common.add_debug_flag(parser)
    args = parser.parse_args(argv)
    for flag, value in (("--eval-every", args.eval_every), ("--eval-frames", args.eval_frames)):
        if value is not None and value < 0:
            parser.error(f"{flag} must be >= 0, got {value}")
    if args.eval_every is not None:
        args.overrides.append(f"train.eval_every={args.eval_every}")
    if args.eval_frames is not None:
        args.overrides.append(f"train.eval_frames={args.eval_frames}")
    return args


def _train(args: argparse.Namespace) -> int:
    sharding_lib.maybe_initialize_distributed()
    preset = args.preset or ("cpu" if jax.default_backend() == "cpu" else "paper")
    workdir = common.writable_dir(args.workdir or Path("runs") / Path(args.scene).name, "workdir")
    scene, config = open_run(
        args.scene,
        args.data_root,
        workdir,
        preset=preset,
        steps=args.steps,
        resume=args.resume,
        overrides=tuple(args.overrides),
    )
    scene = apply_pose_override(scene, *args.poses)
    started = time.perf_counter()
    try:
        check_bad_frames(scene, config)
        print(
            f"training {scene.name} ({config.dataset}, preset {preset}): "
            f"{config.train.stage1_steps} + {config.train.stage2_steps} steps, batch "
            f"{config.train.batch_size} on {jax.device_count()} device(s); workdir {workdir}",
            flush=True,
        )
        result = train.train(config, scene, workdir, resume=args.resume)
    except DataError as error:
        raise common.BadInput(bad_frame_message(error, args.scene, args.data_root)) from error
    rates = ", ".join(
        f"stage {k}: {v:.2f} steps/s" for k, v in sorted(result.steps_per_second.items())
    )
    print(
        f"trained in {time.perf_counter() - started:.0f} s ({rates}); "
        f"checkpoint {result.last_checkpoint} in {workdir / checkpoint.CHECKPOINTS_DIR}"
    )
    if args.no_eval:
        return common.EXIT_OK
    summary = evaluate_test_split(result.state.params, scene, result.config, workdir)
    print(format_summary(summary))
    return common.EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """``bin/train``: train a scene, then evaluate its test split; returns the exit code."""
    args = parse_args(argv)
    return common.run("train", lambda: _train(args), args.debug, failures=(train.TrainingDiverged,))
