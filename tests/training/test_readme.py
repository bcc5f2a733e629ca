"""The README's Python snippets run as written (one namespace, in order, as a reader pastes them)."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[2] / "README.md"


def test_readme_python_snippets_run_as_written():
    # the DF snippet used an undefined encoder / anchors / negatives: it could not run as written
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert len(blocks) >= 2
    ns: dict = {}
    for block in blocks:
        exec(compile(block, str(README), "exec"), ns)
    res = ns["res"]
    assert -1.0 <= res.df <= 1.0 and res.pos > 0 and res.neg > 0
    assert abs(res.df - (res.neg - res.pos) / (res.neg + res.pos)) < 1e-9  # DF = (neg - pos) / (neg + pos)
    assert ns["positives"].shape == (8, 16, 9, 84, 84) and ns["negatives"].shape == (8, 7, 9, 84, 84)
