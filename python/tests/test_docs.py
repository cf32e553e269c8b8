"""The documentation's Python runs: every ```python block of docs/python.md
and of README.md, in order, in one namespace, from the repository root
(the block that imports matplotlib only where it is installed)."""

import importlib.util
import re

import pytest

from conftest import ROOT

BLOCK = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def blocks(page: str) -> list[str]:
    return BLOCK.findall((ROOT / page).read_text(encoding="utf-8"))


@pytest.mark.parametrize("page", ["docs/python.md", "README.md"])
def test_python_blocks_run(page, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    found = blocks(page)
    assert found, f"no python blocks in {page}"
    namespace: dict = {}
    have_matplotlib = importlib.util.find_spec("matplotlib") is not None
    ran = 0
    for k, code in enumerate(found):
        if "matplotlib" in code and not have_matplotlib:
            continue
        exec(compile(code, f"{page} python block {k + 1}", "exec"), namespace)
        ran += 1
    assert ran >= len(found) - 1
