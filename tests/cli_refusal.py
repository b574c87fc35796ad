"""One helper for door tests: a host CLI call that must be refused with exit 2 and one error line."""

from __future__ import annotations

from host.__main__ import main


def refused_in_one_line(argv: list[str], capsys) -> str:
    """Run ``python -m host ARGV`` in-process; assert exit 2, no traceback and exactly one
    ``error:`` line on stderr, and return that line."""
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    lines = [line for line in err.strip().splitlines() if "error:" in line]
    assert len(lines) == 1, err
    return lines[0]
