"""Print one of the two first-screen commands of the README: ``main`` (install and run the main
job) or ``test`` (install and run the tests). CI runs the printed command verbatim, so the
README's promise is what CI checks."""

from __future__ import annotations

import re
import sys
from pathlib import Path


def first_screen_commands(readme: str) -> list[str]:
    """The command lines of the README's fenced ``bash`` blocks, in order (comments dropped)."""
    blocks = re.findall(r"```bash\n(.*?)```", readme, flags=re.S)
    return [
        line.strip()
        for block in blocks
        for line in block.splitlines()
        if line.strip() and not line.lstrip().startswith("#")
    ]


def main(path: str, which: str) -> None:
    commands = first_screen_commands(Path(path).read_text(encoding="utf-8"))
    wanted = [c for c in commands if ("pytest" in c) == (which == "test")]
    if not wanted:
        sys.exit(f"{path}: no {which} command in a ```bash block")
    print(wanted[0])


if __name__ == "__main__":
    main(*sys.argv[1:3])
