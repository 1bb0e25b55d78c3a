"""Print the README's N-th set-up command (1: the main job, 2: the tests), as written.

CI runs exactly what a newcomer copies from the README: the fenced ``bash`` blocks of the
"Set-up" section, in order. A README without two such blocks fails CI here.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path


def setup_commands(readme: str) -> list[str]:
    section = re.search(r"^## Set-up.*?(?=^## )", readme, flags=re.S | re.M)
    if section is None:
        raise SystemExit("README.md has no '## Set-up' section")
    return [b.strip() for b in re.findall(r"^```bash\n(.*?)^```", section.group(0),
                                          flags=re.S | re.M)]


if __name__ == "__main__":
    n = int(sys.argv[1])
    blocks = setup_commands(Path(__file__).resolve().parents[1].joinpath("README.md").read_text())
    if len(blocks) < n:
        raise SystemExit(f"README.md's Set-up section has {len(blocks)} bash blocks, not {n}")
    print(blocks[n - 1])
