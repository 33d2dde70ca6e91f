"""Every Python code block of the README runs, in order, in one namespace (as a reader would
paste them into one session), from a scratch folder that sees the repository's results/."""

from __future__ import annotations

import importlib.util
import os
import re
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
warnings.filterwarnings("ignore", category=UserWarning)


def python_blocks() -> list[tuple[int, str]]:
    """(line, source) of every fenced ```python block of README.md."""
    text = (ROOT / "README.md").read_text()
    out = []
    for m in re.finditer(r"^```python\n(.*?)^```", text, flags=re.S | re.M):
        out.append((text[: m.start()].count("\n") + 1, m.group(1)))
    return out


def test_the_readme_has_python_blocks():
    assert len(python_blocks()) >= 6


def test_every_python_block_of_the_readme_runs(tmp_path, monkeypatch):
    os.symlink(ROOT / "results", tmp_path / "results")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("CERTGYM_PROGRESS", "0")
    namespace: dict = {"__name__": "readme"}
    ran = 0
    for line, source in python_blocks():
        if "RecordVideo" in source and importlib.util.find_spec("moviepy") is None:
            continue  # Gymnasium's video recorder needs moviepy, an optional extra
        try:
            exec(compile(source, f"README.md:{line}", "exec"), namespace)
        except Exception as err:  # noqa: BLE001 (name the block that failed)
            pytest.fail(f"README.md block at line {line} raised {type(err).__name__}: {err}")
        ran += 1
    assert ran >= 5
