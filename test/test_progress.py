"""The dependency-free progress bar of the command-line tools."""

import io

import pytest

from cross_pcr_ros.progress import ProgressBar, format_duration


class _Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize('seconds, text', [(0, '0:00'), (59.4, '0:59'), (61, '1:01'),
                                           (3600, '1:00:00'), (3725, '1:02:05'),
                                           (-1, '?'), (float('inf'), '?'),
                                           (float('nan'), '?')])
def test_format_duration(seconds, text):
    assert format_duration(seconds) == text


def test_lines_are_throttled_but_first_and_last_always_written():
    clock, out = _Clock(), io.StringIO()
    bar = ProgressBar(10, 'step', label='train', stream=out, interval=5.0, clock=clock)
    for step in range(1, 11):
        clock.now += 1.0  # one second per step
        bar.update(step, f'loss {1.0 / step:.3f}')
    bar.close()
    lines = out.getvalue().splitlines()
    # Step 1, then every 5 s (steps 6), then the last one.
    assert [line.split()[1] for line in lines] == ['1/10', '6/10', '10/10']
    assert lines[0] == 'train 1/10 (10%) 1.00 s/step ETA 0:09 loss 1.000'
    assert lines[-1] == 'train 10/10 (100%) 1.00 s/step loss 0.100'  # no ETA when done


def test_a_run_that_stops_early_still_logs_its_last_state():
    clock, out = _Clock(), io.StringIO()
    bar = ProgressBar(10, 'step', label='train', stream=out, interval=5.0, clock=clock)
    for step in range(1, 9):         # stops at 8 of 10: the last line was held back
        clock.now += 1.0
        bar.update(step)
    bar.close()
    bar.close()                      # once only
    assert [line.split()[1] for line in out.getvalue().splitlines()] == ['1/10', '6/10', '8/10']


def test_terminal_bar_redraws_in_place_and_ends_with_a_newline():
    clock, out = _Clock(), _Terminal()
    bar = ProgressBar(4, 'pair', stream=out, width=8, clock=clock)
    clock.now += 2.0
    bar.update(1, 'a much longer trailing text')
    clock.now += 2.0
    bar.update(2, 'short')
    bar.close()
    bar.update(3)  # ignored after close
    text = out.getvalue()
    assert text.count('\r') == 2 and text.endswith('\n') and text.count('\n') == 1
    first, second = text[1:].rstrip('\n').split('\r')
    assert first.startswith('[##......] 1/4  25% | 2.00 s/pair | ETA 0:06 | a much')
    assert second.startswith('[####....] 2/4  50% | 2.00 s/pair | ETA 0:04 | short')
    # The shorter line blanks what the longer one left behind.
    assert len(second) == len(first)


def test_unknown_total_fast_units_and_a_resumed_rate():
    clock, out = _Clock(), io.StringIO()
    bar = ProgressBar(None, 'reg', stream=out, interval=0.0, clock=clock)
    bar.update(0)
    clock.now += 0.5
    bar.update(10)
    assert out.getvalue().splitlines() == ['0 regs elapsed 0:00', '10 regs 20.0 reg/s']
    # Resumed at step 500 of 1000: the rate counts from there, not from step 0.
    out = io.StringIO()
    bar = ProgressBar(None, 'step', stream=out, interval=0.0, clock=clock)
    bar.done = 499
    bar.restart_rate()
    clock.now += 3.0
    bar.update(500, total=1000)
    assert out.getvalue() == '500/1000 (50%) 3.00 s/step ETA 25:00\n'
