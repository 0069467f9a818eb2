"""The documentation shows the code as it is."""

from __future__ import annotations

import inspect
import re
import textwrap
from pathlib import Path

from dcm_torchrl.objectives import DCMLoss

DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_the_dcm_snippet_in_the_algorithm_doc_is_the_code():
    text = (DOCS / "algorithm.md").read_text()
    section = text[text.index("## The code, in one screen") :]
    snippet = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    assert snippet == textwrap.dedent(inspect.getsource(DCMLoss.td_error))
