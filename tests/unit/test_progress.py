"""Progress: a redrawn bar on a terminal, periodic plain lines elsewhere."""

from __future__ import annotations

import io

from services.runtime.progress import Progress


class Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_plain_stream_gets_periodic_lines_and_a_final_one() -> None:
    out = io.StringIO()
    bar = Progress("replay", 100, stream=out, every_s=3600.0)
    for k in range(1, 101):
        bar.update(k)
    bar.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 2  # the first update, then the final line (no redraws in a log)
    assert "\r" not in out.getvalue() and "100/100" in lines[-1] and "100.0%" in lines[-1]


def test_terminal_gets_a_bar_redrawn_in_place() -> None:
    out = Tty()
    bar = Progress("replay", 10, stream=out)
    bar.update(5)
    assert "[" + "#" * 15 + "-" * 15 + "]" in out.getvalue() and "50.0%" in out.getvalue()
    bar.update(10)
    bar.close()
    text = out.getvalue()
    assert text.startswith("\r") and text.endswith("\n") and text.count("\n") == 1
    assert "[" + "#" * 30 + "]" in text.rsplit("\r", 1)[1] and "10/10" in text


def test_unknown_total_reports_a_count() -> None:
    out = io.StringIO()
    bar = Progress("catch-up", stream=out)
    bar.advance(7)
    bar.close()
    assert "7 done" in out.getvalue().splitlines()[-1]
