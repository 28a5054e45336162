"""Progress bars: redraws on a terminal, a few plain lines in a log."""

import io
import time

from lit_safety.progress import LogLines, is_interactive, progress_bar


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_redraw_becomes_a_line_without_its_padding():
    out = io.StringIO()
    lines = LogLines(out)
    lines.write("\rcollect 1/3    ")
    lines.write("\rcollect 2/3")
    lines.write("\rcollect 3/3")
    lines.write("\n")
    lines.write("\rembed 1/2")
    assert out.getvalue() == "collect 1/3\ncollect 2/3\ncollect 3/3\nembed 1/2"


def test_a_bar_in_a_log_writes_its_first_and_last_state_as_lines():
    out = io.StringIO()
    bar = progress_bar(total=60, desc="embed", file=out)
    for _ in range(60):  # 0.3 s: tqdm's own 0.1-s interval would draw 3 times more
        time.sleep(0.005)
        bar.update()
        bar.set_postfix(img_s="900")
    bar.close()
    text = out.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert 2 <= len(lines) <= 3, lines  # the first draw, the last, and none between in 30 s
    assert lines[0].startswith("embed:   0%")
    assert "60/60" in lines[-1] and "img_s=900" in lines[-1]
    assert text.endswith("\n") and all(line == line.rstrip() for line in lines)
    assert bar.maxinterval >= bar.mininterval == 30  # tqdm's monitor would draw every 10 s


def test_a_bar_on_a_terminal_redraws_in_place():
    out = Terminal()
    bar = progress_bar(total=3, desc="collect", file=out, mininterval=0)
    for _ in range(3):
        bar.update()
    bar.close()
    assert out.getvalue().count("\r") >= 3
    assert is_interactive(out) and not is_interactive(io.StringIO())
