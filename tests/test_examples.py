"""Every example runs and prints what it promises, and so does the README's Python snippet."""

from __future__ import annotations

import re
import runpy
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))

#: Per example, lines its output must contain (regular expressions). An example without an entry
#: fails: a new example needs its expectations written here.
EXPECT: dict[str, list[str]] = {
    "01_one_tick.py": [
        r"^status: solved$",
        r"^active fixtures: none$",
        r"^tip motion error: 0\.\d\d nm$",
    ],
    "02_short_path.py": [
        r"^waypoints_reached: 10$",
        r"^constraint_violations: 0$",
        r"^mean_error_mm: 0\.[0-6]\d*$",
    ],
}


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_example_runs(path, capsys):
    """The example runs to its end and prints the lines it is documented to print."""
    assert path.name in EXPECT, f"add the expected output of {path.name} to EXPECT"
    runpy.run_path(str(path), run_name="__main__")
    out = capsys.readouterr().out
    for pattern in EXPECT[path.name]:
        assert re.search(pattern, out, flags=re.M), f"{path.name}: no line matches {pattern!r}"


def test_readme_python_snippet_runs(capsys):
    text = (ROOT / "README.md").read_text()
    (code,) = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    exec(compile(code, "README.md", "exec"), {})
    assert "Status.SOLVED" in capsys.readouterr().out
