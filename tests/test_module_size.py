"""No module of the project's packages is over 500 lines (docs/architecture.md, "Module size").

Tests and benchmarks are not counted. A module that grows past the limit is split along
its seams, each part in the package of the code it came from.
"""

from __future__ import annotations

from pathlib import Path

from tests.test_layering import RANK

REPO = Path(__file__).resolve().parent.parent
MAX_LINES = 500


def test_no_module_is_over_500_lines():
    long = []
    for pkg in RANK:
        if pkg == "bench":
            continue
        for path in sorted((REPO / pkg).rglob("*.py")):
            n = len(path.read_text().splitlines())
            if n > MAX_LINES:
                long.append(f"{path.relative_to(REPO)}: {n} lines")
    assert not long, f"modules over {MAX_LINES} lines (split them on their seams):\n" + "\n".join(long)
