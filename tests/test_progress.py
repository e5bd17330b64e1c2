"""Progress output: a tqdm bar on a terminal, plain lines (no carriage return) elsewhere."""

import io

from tqdm.auto import tqdm

from sgl_jax import progress


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_plain_lines_every_n_steps_and_at_the_end():
    stream = io.StringIO()
    bar = progress.progress_bar(total=100, desc="stage 1", unit="step", stream=stream)
    assert isinstance(bar, progress.PlainProgress) and bar.every_steps == 5  # 100 // 20
    for _ in range(12):
        bar.update(1)
    bar.set_postfix(loss="0.5")
    bar.update(1)
    bar.close()
    bar.close()  # closing twice prints nothing more
    lines = stream.getvalue().splitlines()
    assert "\r" not in stream.getvalue()
    assert [line.split(",")[0] for line in lines] == [
        "stage 1: 5/100 step (5%)",
        "stage 1: 10/100 step (10%)",
        "stage 1: 13/100 step (13%)",
    ]
    assert lines[-1].endswith("loss=0.5") and "step/s" in lines[-1]


def test_plain_lines_every_s_seconds_and_when_iterating():
    stream = io.StringIO()
    items = list(progress.progress_bar(range(3), desc="x", stream=stream, every_s=0.0))
    assert items == [0, 1, 2]
    assert [line.split(",")[0] for line in stream.getvalue().splitlines()] == [
        "x: 1/3 it (33%)",
        "x: 2/3 it (67%)",
        "x: 3/3 it (100%)",
    ]
    # A resumed run counts from ``initial``; an unknown total prints only by time.
    stream = io.StringIO()
    bar = progress.progress_bar(total=None, initial=7, unit="frame", stream=stream)
    bar.update(2)
    bar.close()
    assert stream.getvalue().startswith("9 frame, ")


def test_terminal_gets_a_tqdm_bar_and_disabled_prints_nothing():
    terminal = Terminal()
    bar = progress.progress_bar(total=10, stream=terminal, leave=False)
    assert isinstance(bar, tqdm)
    bar.update(10)
    bar.close()
    assert "\r" in terminal.getvalue()
    quiet = io.StringIO()
    bar = progress.progress_bar(total=10, stream=quiet, disable=True)
    bar.update(10)
    bar.close()
    assert quiet.getvalue() == ""
