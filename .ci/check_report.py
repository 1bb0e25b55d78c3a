"""Check a report written by the README's main command, as a reader would open it.

Every image and link of ``index.md`` and ``index.html`` resolves from the report's own folder;
the data validation (section VI) ran and shows figures; the N-day section names the mechanism
of each attack. Exit status 1 with the problems listed otherwise.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

from raccon.reports.links import check_report

MECHANISMS = ("mitm", "jamming", "flooding", "masquerade", "replay", "misdirection")


def section(md: str, title: str) -> str:
    m = re.search(rf"^## {re.escape(title)}.*?(?=^## |\Z)", md, flags=re.S | re.M)
    return m.group(0) if m else ""


def main(report: Path) -> int:
    problems = list(check_report(report))
    md = (report / "index.md").read_text(encoding="utf-8")
    validation = section(md, "Data validation")
    if not validation:
        problems.append("index.md has no data validation section")
    elif "Skipped" in validation:
        problems.append("the data validation was skipped: " + validation.splitlines()[2][:200])
    elif "![" not in validation:
        problems.append("the data validation section shows no figure")
    resiliency = section(md, "Resiliency")
    missing = [m for m in MECHANISMS if m not in resiliency]
    if missing:
        problems.append(f"the resiliency (N-day) section never names: {', '.join(missing)}")
    for p in problems:
        print(f"report check: {p}", file=sys.stderr)
    n_img = md.count("![")
    print(f"report check: {'FAILED' if problems else 'OK'} ({report}, {n_img} figures)")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1])))
