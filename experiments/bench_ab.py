"""Old code against new, side by side in one session: run one benchmark script with each checkout on the path,
alternating, and report the medians of every figure it prints and their new / old ratios.

    python experiments/bench_ab.py OLD_REF [--new REF] [--repeats 3] [--tag NAME] -- SCRIPT [ARGS ...]
    e.g. python experiments/bench_ab.py 94bd273 --tag splat_step -- experiments/bench_fit_ab.py splat 200

OLD_REF (and --new, default: this working tree) are checked out as detached git worktrees in a temporary folder.
Each repeat runs both sides in a fresh process, in the order old, new on odd repeats and new, old on even ones, so a
slow drift of this shared machine's load falls on both. SCRIPT is this tree's copy for both sides (the same
measurement), and its last stdout line must be one JSON object; its numeric fields are what is compared. Results
go to experiments/results/ab[_NAME].md and .json with the command, the date and both commits.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from datetime import datetime, timezone
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def git(*args: str, cwd: Path = REPO) -> str:
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, text=True).stdout.strip()


def checkout(ref: str, where: Path) -> tuple[Path, str]:
    """A detached worktree of `ref` at `where`: (its path, its commit)."""
    git("worktree", "add", "--detach", str(where), ref)
    return where, git("rev-parse", "HEAD", cwd=where)


def run_side(tree: Path, script: list[str]) -> dict:
    """One fresh process with `tree` first on the path and as its working directory (a `python -m fruitsplat`
    that SCRIPT starts would otherwise import the package of the folder it runs in); its last stdout line as JSON."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, str((REPO / script[0]).resolve()), *script[1:]], cwd=tree, env=env,
                         check=True, capture_output=True, text=True)
    lines = [line for line in out.stdout.splitlines() if line.strip()]
    if not lines:
        raise SystemExit(f"bench_ab: {script[0]} printed nothing; its stderr ends:\n{out.stderr[-2000:]}")
    return json.loads(lines[-1])


def compare(old: list[dict], new: list[dict]) -> dict[str, dict]:
    """Per numeric field: the runs, the medians of each side and new / old of the medians."""
    table = {}
    for key, value in old[0].items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        o = [r[key] for r in old]
        n = [r[key] for r in new if key in r]
        if len(n) != len(o):
            continue
        mo, mn = statistics.median(o), statistics.median(n)
        table[key] = {"old": o, "new": n, "old_median": mo, "new_median": mn,
                      "ratio": mn / mo if mo else None}
    return table


def write(table: dict, meta: dict, out_dir: Path, stem: str) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{stem}.json").write_text(json.dumps({**meta, "fields": table}, indent=2) + "\n")
    lines = [f"# A/B: {meta['old']['ref']} against {meta['new']['ref']}\n",
             f"Date: {meta['date']}  \nCommand: `{meta['command']}`  \n"
             f"Old: {meta['old']['commit']}; new: {meta['new']['commit']}{' (plus uncommitted changes)' if meta['new']['dirty'] else ''}.  \n"
             f"Machine: {os.cpu_count()} CPU threads; {meta['repeats']} repeats, alternating sides; medians.\n",
             "| figure | old (runs) | new (runs) | old median | new median | new / old |", "| --- | --- | --- | --- | --- | --- |"]
    fmt = lambda x: f"{x:.4g}"  # noqa: E731
    for key, row in table.items():
        ratio = "" if row["ratio"] is None else f"{row['ratio']:.3f}"
        lines.append(f"| {key} | {', '.join(map(fmt, row['old']))} | {', '.join(map(fmt, row['new']))} | "
                     f"{fmt(row['old_median'])} | {fmt(row['new_median'])} | {ratio} |")
    (out_dir / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main() -> None:
    argv = sys.argv[1:]
    if "--" not in argv:
        raise SystemExit("bench_ab: give the benchmark after `--`, e.g. -- experiments/bench_fit_ab.py splat 200")
    cut = argv.index("--")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old")
    ap.add_argument("--new", default=None, help="a ref for the new side (default: this working tree as it is)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--tag", default="")
    ap.add_argument("--out", type=Path, default=REPO / "experiments" / "results")
    args = ap.parse_args(argv[:cut])
    script = argv[cut + 1:]
    if not script:
        raise SystemExit("bench_ab: no benchmark script after `--`")
    with tempfile.TemporaryDirectory(prefix="bench_ab_") as tmp:
        old_tree, old_commit = checkout(args.old, Path(tmp) / "old")
        try:
            if args.new:
                new_tree, new_commit = checkout(args.new, Path(tmp) / "new")
                dirty = False
            else:
                new_tree, new_commit = REPO, git("rev-parse", "HEAD")
                dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
            runs: dict[str, list[dict]] = {"old": [], "new": []}
            for r in range(args.repeats):
                for side in (("old", "new") if r % 2 == 0 else ("new", "old")):
                    result = run_side(old_tree if side == "old" else new_tree, script)
                    runs[side].append(result)
                    print(f"bench_ab: repeat {r + 1}/{args.repeats} {side}: {json.dumps(result)}", flush=True)
        finally:
            git("worktree", "remove", "--force", str(old_tree))
            if args.new:
                git("worktree", "remove", "--force", str(new_tree))
    meta = {"date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), "command": "python " + " ".join(sys.argv),
            "old": {"ref": args.old, "commit": old_commit},
            "new": {"ref": args.new or "working tree", "commit": new_commit, "dirty": dirty},
            "repeats": args.repeats, "runs": runs}
    write(compare(runs["old"], runs["new"]), meta, args.out, "ab" + (f"_{args.tag}" if args.tag else ""))


if __name__ == "__main__":
    main()
