"""Check a report written by the README's main command, as a reader would open it.

Every image and link of ``index.md`` and ``index.html``, and of every sub-report below them
(``report.md``, ``validation.md``, ``index.md``, ``index.html`` in any subfolder), resolves
from the file's own folder and stays inside the report; ``index.md`` links its sub-reports;
the data validation (section VI) ran and shows figures; the N-day table has a row for each
well-known mechanism (the ``mechanism`` column of ``tables/resiliency--nday.json``). Exit
status 1 with the problems listed otherwise.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

from raccon.reports.links import broken_links, check_report, references

MECHANISMS = ("mitm", "jamming", "flooding", "masquerade", "replay", "misdirection")
SUB_REPORT_NAMES = ("report.md", "validation.md", "index.md", "index.html")
#: sub-reports index.md must link to (relative to the report folder)
LINKED = ("validation/validation.md", "resiliency/evaluate/report.md", "tables")


def section(md: str, title: str) -> str:
    m = re.search(rf"^## {re.escape(title)}.*?(?=^## |\Z)", md, flags=re.S | re.M)
    return m.group(0) if m else ""


def sub_reports(report: Path) -> list[Path]:
    """Every report file below the top level of ``report``, sorted."""
    return sorted(p for name in SUB_REPORT_NAMES for p in report.rglob(name)
                  if p.parent != report and p.is_file())


def nday_problems(report: Path) -> list[str]:
    path = report / "tables" / "resiliency--nday.json"
    try:
        rows = json.loads(path.read_text(encoding="utf-8"))["rows"]
        found = {str(r.get("mechanism")) for r in rows if r.get("attack") != "benign"}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
        return [f"the N-day table {path} cannot be read: {err}"]
    missing = [m for m in MECHANISMS if m not in found]
    if missing:
        return [f"the N-day table ({path.name}) has no row for: {', '.join(missing)}"]
    return []


def main(report: Path) -> int:
    problems = list(check_report(report))
    nested = sub_reports(report)
    for sub in nested:
        problems += broken_links(sub, root=report)
    md = (report / "index.md").read_text(encoding="utf-8")
    linked = {r.target.rstrip("/") for r in references(report / "index.md")
              if r.kind == "link"}
    problems += [f"index.md does not link {target}" for target in LINKED
                 if target not in linked]
    validation = section(md, "Data validation")
    if not validation:
        problems.append("index.md has no data validation section")
    elif "Skipped" in validation:
        problems.append("the data validation was skipped: " + validation.splitlines()[2][:200])
    elif "![" not in validation:
        problems.append("the data validation section shows no figure")
    problems += nday_problems(report)
    for p in problems:
        print(f"report check: {p}", file=sys.stderr)
    n_img = md.count("![")
    print(f"report check: {'FAILED' if problems else 'OK'} ({report}, {n_img} figures, "
          f"{len(nested)} sub-reports)")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1])))
