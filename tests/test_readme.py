"""Every Python code block of the README runs, in order, in one namespace (as a reader would
paste them into one session), from a scratch folder that sees the repository's results/."""

from __future__ import annotations

import json
import re
import sys
import warnings
from pathlib import Path

from background import Command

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


# In a fresh interpreter, as a reader's session would be, from the command's own folder with
# a link to the repository's results/; prints how many blocks ran, or the one that failed.
RUN_BLOCKS = """
import importlib.util, json, os, sys, warnings
sys.path.insert(0, "tests")
from test_readme import ROOT, python_blocks
warnings.filterwarnings("ignore", category=UserWarning)
os.symlink(ROOT / "results", os.path.join(sys.argv[1], "results"))
os.chdir(sys.argv[1])
namespace, ran, failed = {"__name__": "readme"}, 0, None
for line, source in python_blocks():
    if "RecordVideo" in source and importlib.util.find_spec("moviepy") is None:
        continue  # Gymnasium's video recorder needs moviepy, an optional extra
    try:
        exec(compile(source, f"README.md:{line}", "exec"), namespace)
    except Exception as err:  # name the block that failed
        failed = f"README.md block at line {line} raised {type(err).__name__}: {err}"
        break
    ran += 1
print(json.dumps({"ran": ran, "failed": failed}))
"""

BLOCKS = Command(
    "readme-blocks",
    lambda d: [sys.executable, "-c", RUN_BLOCKS, str(d)],
    env={"CERTGYM_PROGRESS": "0"},
)


@BLOCKS.test
def test_every_python_block_of_the_readme_runs():
    out, _ = BLOCKS.result()
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["failed"] is None, res["failed"]
    assert res["ran"] >= 5
