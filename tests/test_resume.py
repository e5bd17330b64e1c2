"""Checkpoints: a run stopped mid-way and resumed ends with the params of an unbroken run of the
same seed (across the stage boundary); a NaN stops training with a clear message and leaves
the last good checkpoint restorable."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from sgl_jax import checkpoint, train
from sgl_jax import config as config_lib
from sgl_jax.config import Config, TrainConfig
from sgl_jax.data import open_scene

from helpers import tiny_config

pytestmark = pytest.mark.slow  # every test here trains


@pytest.fixture(scope="module")
def scene(tiny_scene):
    return open_scene(str(tiny_scene / "tiny"))


def _config(**train_fields) -> Config:
    """The tiny config with short stages, checkpoints every 3 steps, augmentation on (so the
    resumed run must also redraw the same random augmentations) and fewer tracks."""
    fields = dict(
        stage1_steps=3,
        stage2_steps=2,
        learning_rate=1e-3,
        stage2_learning_rate=TrainConfig().stage2_learning_rate,
        checkpoint_every=3,
        keep_checkpoints=2,
        log_every=1,
    )
    fields.update(train_fields)
    config = tiny_config(**fields)
    return dataclasses.replace(
        config,
        data=dataclasses.replace(config.data, augment=True),
        bundle=dataclasses.replace(config.bundle, max_tracks=32),
    )


def _leaves(state):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(state.params.variables)]


@pytest.mark.parametrize("ema_decay", [0.0, 0.5])
def test_stopped_and_resumed_run_equals_unbroken_run(scene, tmp_path, ema_decay):
    """Also with a moving average of the params (``train.ema_decay``), which the optimiser
    state carries through the checkpoint and each stage ends on."""
    config = _config(ema_decay=ema_decay)
    unbroken = train.train(config, scene, tmp_path / "unbroken", progress=False)
    # Stop after step 4 (the first stage-2 step); the newest checkpoint is step 3, so the
    # resumed run redoes step 4, including the stage-2 optimiser reset.
    broken = train.train(config, scene, tmp_path / "broken", progress=False, stop_at=4)
    assert int(broken.state.step) == 4 and broken.last_checkpoint == 3
    resumed = train.train(config, scene, tmp_path / "broken", progress=False, resume=True)
    assert resumed.resumed_from == 3
    assert int(resumed.state.step) == int(unbroken.state.step) == 5
    for a, b in zip(_leaves(unbroken.state), _leaves(resumed.state), strict=True):
        np.testing.assert_array_equal(a, b)
    moved = max(
        float(np.max(np.abs(a - b)))
        for a, b in zip(_leaves(unbroken.state), _leaves(broken.state), strict=True)
    )
    assert moved > 0  # step 5 changed the params, so the equality above is not vacuous
    if ema_decay:  # the run ended on stage 2's average, which differs from its raw params
        average = resumed.state.opt_state[-1].average
        for a, b in zip(_leaves(resumed.state), jax.tree_util.tree_leaves(average), strict=True):
            np.testing.assert_array_equal(a, b)
    # keep_checkpoints=2: steps 3 and 5 remain; the saved config sits beside them.
    steps = sorted(int(p.name) for p in (tmp_path / "broken" / "checkpoints").iterdir())
    assert steps == [3, 5]
    assert (tmp_path / "broken" / "checkpoints" / "5" / "config").is_dir()
    assert (tmp_path / "broken" / checkpoint.RUN_CONFIG_FILE).exists()
    lines = (tmp_path / "broken" / train.METRICS_FILE).read_text().splitlines()
    assert len(lines) == 4 + 2  # steps 1-4, then 4-5 again after the resume


def test_nan_stops_with_step_and_stage_and_keeps_last_good_checkpoint(scene, tmp_path):
    # A learning rate of 1e30 makes the weights overflow after the first update.
    config = _config(learning_rate=1e30, checkpoint_every=1, stage1_steps=4, stage2_steps=0)
    with pytest.raises(train.TrainingDiverged, match=r"step 1 \(stage 1\).*checkpoint 1"):
        train.train(config, scene, tmp_path, progress=False)
    manager = checkpoint.checkpoint_manager(tmp_path, config.train)
    assert manager.latest_step() == 1
    from sgl_jax import model

    target = train.create_train_state(
        model.init_params(jax.random.PRNGKey(0), config.model), config.train
    )
    state, step = checkpoint.restore_checkpoint(manager, target)
    assert step == 1 and int(state.step) == 1
    assert all(np.all(np.isfinite(x)) for x in _leaves(state))


def _stages(stage1: int, stage2: int) -> TrainConfig:
    return TrainConfig(stage1_steps=stage1, stage2_steps=stage2)


@pytest.mark.parametrize(
    "done, requested, step, expected, says",
    [
        # The case: 55 + 5 finished at 60, resumed with --steps 80 (73 + 7): stage 1
        # stays 55 steps and stage 2 takes the rest.
        ((55, 5), (73, 7), 60, (55, 25), "stage 2 runs to step 80 (25 steps in all)"),
        # At the stage boundary stage 1 is finished: the next stage is extended.
        ((55, 5), (73, 7), 55, (55, 25), "finished at step 55, kept"),
        # Inside stage 1 nothing is finished: the requested split holds ...
        ((55, 5), (73, 7), 30, (73, 7), "stage 1 runs to step 73, then stage 2 for 7"),
        # ... but stage 1 never ends before the step already reached.
        ((55, 5), (22, 10), 30, (30, 2), "in stage 1 (was 55 steps)"),
        ((55, 5), (55, 5), 60, (55, 5), "nothing left to train"),
    ],
)
def test_resume_keeps_finished_stages_and_extends_the_current_one(
    done, requested, step, expected, says
):
    plan, line = train.resume_stages(_stages(*done), _stages(*requested), step)
    assert (plan.stage1_steps, plan.stage2_steps) == expected
    assert line.startswith(f"resuming at step {step}") and says in line
    assert "\n" not in line
    # Never back to an earlier stage: a step at or past the old stage 1 stays in stage 2.
    if step >= done[0]:
        assert plan.stage1_steps == done[0] <= step


def test_resume_past_the_requested_total_is_an_error():
    with pytest.raises(ValueError, match="step 60, past the requested 50"):
        train.resume_stages(_stages(55, 5), _stages(45, 5), 60)


def test_resumed_run_with_more_steps_extends_stage_2(scene, tmp_path, capsys):
    """3 + 2 steps, then resumed asking for 6 + 3: steps 6-9 are stage 2 (not stage 1 on the
    stage-2 state), the saved config says 3 + 6, and one line said so."""
    first = train.train(_config(), scene, tmp_path, progress=False)
    assert int(first.state.step) == 5
    capsys.readouterr()
    more = _config(stage1_steps=6, stage2_steps=3)
    resumed = train.train(more, scene, tmp_path, progress=False, resume=True)
    out = capsys.readouterr().out
    assert "resuming at step 5 after stage 1 (finished at step 3, kept)" in out
    assert resumed.resumed_from == 5 and int(resumed.state.step) == 9
    assert (resumed.config.train.stage1_steps, resumed.config.train.stage2_steps) == (3, 6)
    saved = config_lib.load_json(Config, tmp_path / checkpoint.RUN_CONFIG_FILE)
    assert (saved.train.stage1_steps, saved.train.stage2_steps) == (3, 6)
    rows = [json.loads(line) for line in (tmp_path / train.METRICS_FILE).open()]
    assert [(r["step"], r["stage"]) for r in rows][5:] == [(6, 2), (7, 2), (8, 2), (9, 2)]
    # The stage-2 rate of the longer stage 2 decays over its 6 steps (not restarted).
    rates = [r["learning_rate"] for r in rows[5:]]
    assert rates == sorted(rates, reverse=True) and rates[-1] < rates[0]
