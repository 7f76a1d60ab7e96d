"""experiments/results/ -> experiments/results/README.md: one row per result, with what it measures, the command
that made it, its date, the commit that added it, and who cites it.

A result is the files sharing a stem (`pipeline.md`, `pipeline.json`). "cited by" lists the docs, code and config
that name the result: a result no page cites any more is superseded, and `--archive` moves it (git mv) to
experiments/results/archive/, where it is kept for the figures other results quote.

    python experiments/index_results.py [--archive]     # rewrites experiments/results/README.md
"""

from __future__ import annotations

import re
import subprocess
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
INDEX = RESULTS / "README.md"
ARCHIVE = RESULTS / "archive"
# where a citation makes a result current: the user's pages, the code and configs (not other results)
CITERS = ["README.md", "docs", "fruitsplat", "conf", "experiments"]
DATE = re.compile(r"20\d\d-[01]\d-[0-3]\d")
COMMAND = re.compile(r"`((?:python|fruitsplat)[^`]*)`")


def results(folder: Path = RESULTS) -> dict[str, list[Path]]:
    """Stem -> the result's files in `folder` (the index itself left out)."""
    out: dict[str, list[Path]] = defaultdict(list)
    for path in sorted(folder.iterdir()) if folder.is_dir() else []:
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


def row(stem: str, files: list[Path], citers: list[str], folder: Path) -> str:
    title, command, date = describe(files)
    links = ", ".join(f"[{f.suffix[1:]}]({f.relative_to(RESULTS)})" for f in files)
    shown = f"`{command}`" if command else ""
    cited = ", ".join(citers) if citers else ("superseded: cited by no page" if folder == ARCHIVE else "")
    return f"| `{stem}` ({links}) | {title.replace('|', '/')} | {shown} | {date} | {added_in(files[0])} | {cited} |"


def archive(current: dict[str, list[Path]]) -> int:
    """Move every current result no page cites to archive/ (git mv); returns how many moved."""
    ARCHIVE.mkdir(exist_ok=True)
    moved = 0
    for stem, files in current.items():
        if not cited_by(stem, files):
            for f in files:
                subprocess.run(["git", "mv", str(f), str(ARCHIVE / f.name)], cwd=ROOT, check=True)
            moved += 1
    return moved


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--archive", action="store_true", help="move results no page cites to archive/")
    args = ap.parse_args()
    if args.archive:
        print(f"archived {archive(results())} results no page cites")
    current = [row(stem, files, cited_by(stem, files), RESULTS) for stem, files in results().items()]
    old = [row(stem, files, cited_by(stem, files), ARCHIVE) for stem, files in results(ARCHIVE).items()]
    header = "| result | what it measures | command | date | added in | cited by |\n| --- | --- | --- | --- | --- | --- |\n"
    INDEX.write_text(
        "# Results\n\n"
        "Every result, one row each: what it measures, the command that made it (where the result names one), its\n"
        "date, the commit that added it, and the pages, code and configs that cite it. Made by\n"
        "`python experiments/index_results.py`; run it again after adding a result.\n\n"
        "## Current\n\n" + header + "\n".join(current) + "\n\n"
        "## Superseded (archive/)\n\n"
        "Results later measurements replaced, kept for the figures other results quote, and the dated histories\n"
        "(`*_history`) behind a current summary (`recall`, `photos_sfm`), whose sections the docs name.\n\n" + header + "\n".join(old) + "\n")
    print(f"wrote {INDEX}: {len(current)} current results, {len(old)} superseded")


if __name__ == "__main__":
    main()
