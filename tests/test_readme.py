"""Every Python block of the README runs as written (at reduced image sizes), so the README
cannot drift from the library."""

import os
import re

import pytest

from conftest import SHARED

README = os.path.join(os.path.dirname(__file__), os.pardir, "README.md")

#: the sizes a reader would use, and the ones the suite can afford
SMALLER = [(r"\b512, 512\b", "48, 48"), (r"\b128, 128\b", "32, 32"), (r"\b64, 64\b", "16, 16"),
           (r"frames=48, width=256, height=256", "frames=2, width=32, height=32")]


def _blocks():
    with open(README, encoding="utf-8") as fh:
        text = fh.read()
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_the_readme_has_python_blocks():
    assert len(_blocks()) >= 3


@pytest.mark.parametrize("index", range(len(_blocks())))
def test_readme_block_runs(index, tmp_path, monkeypatch):
    code = _blocks()[index]
    if "../shared/scenes/" in code:
        if not os.path.isdir(SHARED):
            pytest.skip("shared scenes not available")
        code = code.replace("../shared/scenes/", SHARED.rstrip("/") + "/")
    for pattern, small in SMALLER:
        code = re.sub(pattern, small, code)
    monkeypatch.chdir(tmp_path)                   # what a block writes lands here
    exec(compile(code, f"README.md block {index}", "exec"), {"__name__": "__readme__"})
