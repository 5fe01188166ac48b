"""The one progress bar (training steps, evaluation pairs)."""

import io

from adamatcher_jax.progress import Progress


def test_progress_bar_counts_from_its_start_and_ends_the_line():
    s = io.StringIO()
    bar = Progress(10, start=4, unit="steps", stream=s)
    bar.update(4)
    assert s.getvalue().endswith("[############..................] 4/10 steps ETA --:--:--")  # no rate yet
    bar.t0 -= 2.0  # 3 steps in 2 s: the 3 left take 2 s
    bar.update(7, "loss 1.2500")
    line = s.getvalue().split("\r")[-1]
    assert line.startswith("[#####################.........] 7/10 steps loss 1.2500 ETA 00:00:02")
    bar.close()
    assert s.getvalue().endswith("\n")
