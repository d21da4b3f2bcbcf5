"""Every python snippet of docs/integrations.md runs (those needing an absent package are skipped)."""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

DOC = Path(__file__).resolve().parents[2] / "docs" / "integrations.md"
BLOCKS = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)


def importable(name: str) -> bool:
    try:
        importlib.import_module(name)
    except ImportError:
        return False
    return True


def test_the_document_has_snippets_for_every_integration():
    text = "\n".join(BLOCKS)
    for name in ("TorchFlowPolicy", "DVACLeRobotPolicy", "sample_with_scheduler", "Gr00tFlowCapture",
                 "DVACActionChunkBroker", "jax_sample_with_estimates"):
        assert name in text, name


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_snippet_runs(index, capsys):
    code = BLOCKS[index]
    first = code.splitlines()[0].strip()
    if first.startswith("# not-run:"):
        pytest.skip(first[2:])
    if first.startswith("# requires:"):
        for name in (n.strip() for n in first.split(":", 1)[1].split(",")):
            if not importable(name):
                pytest.skip(f"snippet {index} needs {name}, which is not installed")
    exec(compile(code, f"{DOC.name}[python block {index}]", "exec"), {"__name__": f"doc_snippet_{index}"})
    assert capsys.readouterr().out.strip(), "every runnable snippet prints its result"
