"""experiments/results/ -> experiments/results/README.md: one row per result, with what it measures, the command
that made it, its date, the commit that added it, and who cites it.

A result is the files sharing a stem (`pipeline.md`, `pipeline.json`). "cited by" lists the docs, code and config
that name the result: a result no page cites any more is history, kept for the figures others quote.

    python experiments/index_results.py          # rewrites experiments/results/README.md
"""

from __future__ import annotations

import re
import subprocess
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
INDEX = RESULTS / "README.md"
# where a citation makes a result current: the user's pages, the code and configs (not other results)
CITERS = ["README.md", "docs", "fruitsplat", "conf", "experiments"]
DATE = re.compile(r"20\d\d-[01]\d-[0-3]\d")
COMMAND = re.compile(r"`((?:python|fruitsplat)[^`]*)`")


def results() -> dict[str, list[Path]]:
    """Stem -> the result's files (the index itself left out)."""
    out: dict[str, list[Path]] = defaultdict(list)
    for path in sorted(RESULTS.iterdir()):
        if path.is_file() and path != INDEX:
            out[path.stem].append(path)
    return dict(out)


def describe(files: list[Path]) -> tuple[str, str, str]:
    """(what it measures, the command, the date) from the result's markdown, or its JSON."""
    text = next((f.read_text(errors="replace") for f in files if f.suffix == ".md"), "")
    if not text:
        text = next((f.read_text(errors="replace") for f in files if f.suffix == ".json"), "")
    title = next((line.lstrip("# ").strip() for line in text.splitlines() if line.startswith("#")), "")
    command = COMMAND.search(text)
    date = DATE.search(text)
    return title or files[0].name, command.group(1) if command else "", date.group(0) if date else ""


def added_in(path: Path) -> str:
    out = subprocess.run(["git", "log", "--diff-filter=A", "--format=%h", "--", str(path)], cwd=ROOT,
                         capture_output=True, text=True)
    lines = out.stdout.split()
    return lines[-1] if lines else ""


def cited_by(stem: str, files: list[Path]) -> list[str]:
    """The files outside experiments/results/ that name one of the result's files."""
    names = [f.name for f in files]
    pattern = "|".join(re.escape(n) for n in names)
    out = subprocess.run(["git", "grep", "-l", "-E", pattern, "--", *CITERS, f":!{RESULTS.relative_to(ROOT)}"],
                         cwd=ROOT, capture_output=True, text=True)
    return [line for line in out.stdout.splitlines() if line]


def main() -> None:
    rows = []
    for stem, files in results().items():
        title, command, date = describe(files)
        citers = cited_by(stem, files)
        links = ", ".join(f"[{f.suffix[1:]}]({f.name})" for f in files)
        shown = f"`{command}`" if command else ""
        rows.append(f"| `{stem}` ({links}) | {title.replace('|', '/')} | {shown} | {date} | {added_in(files[0])} | "
                    f"{', '.join(citers) if citers else 'history: cited by no page'} |")
    INDEX.write_text(
        "# Results\n\n"
        "Every result in this folder, one row each: what it measures, the command that made it (where the result\n"
        "names one), its date, the commit that added it, and the pages, code and configs that cite it. A result\n"
        "none of them cites is history: superseded by later measurements, kept for the figures other results\n"
        "quote. Made by `python experiments/index_results.py`; run it again after adding a result.\n\n"
        "| result | what it measures | command | date | added in | cited by |\n"
        "| --- | --- | --- | --- | --- | --- |\n" + "\n".join(rows) + "\n")
    print(f"wrote {INDEX}: {len(rows)} results")


if __name__ == "__main__":
    main()
