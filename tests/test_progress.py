"""Progress output in a log is whole lines, a few of them, never carriage-return redraws."""

import io

from harness.progress import LINE_EVERY, LineBar, bar


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_log_gets_one_line_per_tenth_and_no_carriage_returns():
    log = io.StringIO()
    for _ in bar(range(5000), desc="rows", file=log):
        pass
    text = log.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert len(lines) == 11  # 0%, 10%, ..., 100%
    assert lines[-1].startswith("rows: 100%") and "5000/5000" in lines[-1]


def test_an_unknown_total_prints_a_line_every_few_items_and_the_last_count():
    log = io.StringIO()
    with bar(desc="solves", file=log) as shown:
        for _ in range(2 * LINE_EVERY + 7):
            shown.update(1)
    lines = log.getvalue().splitlines()
    assert len(lines) == 4 and lines[-1].startswith(f"solves: {2 * LINE_EVERY + 7}it")


def test_an_interrupted_run_ends_its_log_with_where_it_stopped():
    log = io.StringIO()
    shown = bar(total=100, desc="train", file=log)
    shown.update(37)
    shown.close()
    assert log.getvalue().splitlines()[-1].startswith("train:  37%")


def test_a_terminal_keeps_the_live_bar_and_no_progress_prints_nothing():
    tty = Terminal()
    live = bar(range(3), file=tty)
    assert not isinstance(live, LineBar)
    list(live)
    assert "\r" in tty.getvalue()
    quiet = io.StringIO()
    list(bar(range(3), progress=False, file=quiet))
    assert quiet.getvalue() == ""
