"""The one progress display (training steps, evaluation pairs, reconstruction pairs): a bar on a
terminal, a line per 10 % in a log."""

import io
import subprocess
import sys

from adamatcher_jax.progress import Progress


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_progress_bar_on_a_terminal_counts_from_its_start_and_ends_the_line():
    s = _Tty()
    bar = Progress(10, start=4, unit="steps", stream=s)
    assert bar.tty
    bar.update(4)
    assert s.getvalue().endswith("[############..................] 4/10 steps ETA --:--:--")  # no rate yet
    bar.t0 -= 2.0  # 3 steps in 2 s: the 3 left take 2 s
    bar.update(7, "loss 1.2500")
    line = s.getvalue().split("\r")[-1]
    assert line.startswith("[#####################.........] 7/10 steps loss 1.2500 ETA 00:00:02")
    assert "\n" not in s.getvalue()  # redrawn in place
    bar.close()
    assert s.getvalue().endswith("\n")


def test_progress_in_a_log_prints_a_line_per_ten_percent_and_no_carriage_return():
    s = io.StringIO()  # not a terminal
    bar = Progress(200, unit="pairs", stream=s)
    assert not bar.tty
    for i in range(1, 201):
        bar.update(i, f"pair {i}")
    bar.close()
    text = s.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert len(lines) == 11, lines  # the first item (the run has started), 10 %, 20 %, ..., 100 %
    assert lines[0].startswith("  0% 1/200 pairs pair 1 ETA ")
    assert lines[1].startswith(" 10% 20/200 pairs pair 20 ETA ")
    assert lines[-1].startswith("100% 200/200 pairs pair 200 ETA ")
    assert text.endswith("\n") and max(map(len, lines)) < 80


def test_progress_of_a_short_or_resumed_run_in_a_log():
    s = io.StringIO()
    bar = Progress(3, start=1, unit="steps", stream=s)
    for i in (1, 2, 3):
        bar.update(i)
    bar.close()
    assert [x.split(" ETA")[0] for x in s.getvalue().splitlines()] == [" 33% 1/3 steps", " 66% 2/3 steps", "100% 3/3 steps"]


def test_progress_of_a_process_piped_to_a_file_is_line_mode():
    """The stream's own isatty decides: stderr redirected to a pipe gets lines."""
    code = "from adamatcher_jax.progress import Progress\nb = Progress(4)\n[b.update(i) for i in range(1, 5)]\nb.close()"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "\r" not in r.stderr and len(r.stderr.splitlines()) == 4, r.stderr
