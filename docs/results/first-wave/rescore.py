#!/usr/bin/env python3
"""The first wave's tables read again on all trials, as this wave scores them.

The first wave's `table.json` averaged only the trials that did not fail, but kept every
trial's outcome: `{"flown": {"pixel_error": ...}}`, or the reason it failed. This prints each
table's cells as this wave's headline: the mean over all trials, a failed trial at the error of
holding the path's first waypoint throughout (`hold_start_penalty` in
crates/cli/src/experiment/report.rs; for Table I's paths it is the MBRL row of
docs/results/table1, whose every trial failed). The first wave did not keep what a failed trial
flew before it failed, so a failure scores the penalty alone: a lower bound of this wave's
"worse of what it flew and the penalty".

    python3 docs/results/first-wave/rescore.py [docs/results/first-wave/table1 ...]
"""

import json
import pathlib
import sys

# The hold-start penalty of each path, in pixels (docs/results/table1/table.json, MBRL).
PENALTY_PX = {"circle": 191.5, "square": 231.7, "figure8": 123.5}
NAMES = {
    "latent": "Ours (unknown variable)",
    "known": "Ours (known variable)",
    "mbrl": "MBRL",
    "history": "MBRL with history",
    "pid": "PID controller",
    "oracle": "Oracle (CEM on the simulator)",
}


def rescore(directory: pathlib.Path) -> str:
    table = json.loads((directory / "table.json").read_text())["table"]
    columns = [f"{c['path']}-{c['cable_cm']}cm" for c in table["columns"]]
    paths = [c["path"] for c in table["columns"]]
    lines = [
        f"{directory}: all trials, a failure at the hold-start penalty",
        "",
        "| method | " + " | ".join(c.replace("-", " ") for c in columns) + " |",
        "|---" * (len(columns) + 1) + "|",
    ]
    for method, cells in table["cells"].items():
        row = []
        for column, path in zip(columns, paths):
            cell = cells.get(column)
            if cell is None:
                row.append("–")
                continue
            if path not in PENALTY_PX and cell["failed"]:
                row.append(f"(no penalty for {path}; {cell['trials'] - cell['failed']}/{cell['trials']} flown)")
                continue
            errors = [
                o["flown"]["pixel_error"] if isinstance(o, dict) and "flown" in o else PENALTY_PX[path]
                for o in cell["outcomes"]
            ]
            mean = sum(errors) / len(errors)
            # The sample standard deviation, as `Stat::of` in report.rs.
            n = len(errors)
            std = (sum((e - mean) ** 2 for e in errors) / (n - 1)) ** 0.5 if n > 1 else 0.0
            flown = cell["trials"] - cell["failed"]
            row.append(f"{mean:.1f} ± {std:.1f} ({flown}/{cell['trials']} flown)")
        lines.append(f"| {NAMES.get(method, method)} | " + " | ".join(row) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    here = pathlib.Path(__file__).parent
    targets = [pathlib.Path(a) for a in sys.argv[1:]] or sorted(
        p.parent for p in here.glob("*/table.json") if "cells" in json.loads(p.read_text()).get("table", {})
    )
    print("\n\n".join(rescore(t) for t in targets))
