#!/usr/bin/env python3
"""The README's result tables are what the examples print, timings aside.

Runs `peer_table`, `peer_table --lap-time` and `f1tenth_table` (release builds, the real
tracks from ../shared), finds the README table with the same header line, and compares
every row but the columns measured in ms. Two of these tables had fallen behind the code
(the F1TENTH laps predated the trapezoidal QSS), so CI now holds them to it. Exits 1 with
the differing rows, naming the command to rerun.
"""
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()

RUNS = [
    ["peer_table"],
    ["peer_table", "--", "--lap-time"],
    ["f1tenth_table"],
]


def tables(text):
    """Every Markdown table in `text`: (header line, rows as lists of cells)."""
    out, lines = [], text.splitlines()
    i = 0
    while i < len(lines):
        if lines[i].startswith("|") and i + 1 < len(lines) and lines[i + 1].startswith("|---"):
            header = lines[i].strip()
            rows = []
            j = i + 2
            while j < len(lines) and lines[j].startswith("|"):
                rows.append([c.strip() for c in lines[j].strip().strip("|").split("|")])
                j += 1
            out.append((header, rows))
            i = j
        else:
            i += 1
    return out


def timing_free(header, rows):
    cells = [c.strip() for c in header.strip("|").split("|")]
    keep = [k for k, c in enumerate(cells) if not c.endswith(" ms")]
    return [[r[k] for k in keep if k < len(r)] for r in rows]


readme_tables = {h: rows for h, rows in tables(README)}
failed = False
for run in RUNS:
    cmd = ["cargo", "run", "--release", "--quiet", "--example", *run]
    printed = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=True).stdout
    for header, rows in tables(printed):
        shown = readme_tables.get(header)
        if shown is None:
            print(f"README has no table headed {header!r} ({' '.join(cmd)})")
            failed = True
            continue
        want, have = timing_free(header, rows), timing_free(header, shown)
        if want != have:
            failed = True
            print(f"README table {header[:60]!r}… differs from `{' '.join(cmd)}`:")
            for w, h in zip(want, have):
                if w != h:
                    print(f"  printed {' | '.join(w)}\n  README  {' | '.join(h)}")
            if len(want) != len(have):
                print(f"  {len(want)} rows printed, {len(have)} in the README")
        else:
            print(f"ok: {' '.join(run)}: {len(rows)} rows as in the README")
sys.exit(1 if failed else 0)
