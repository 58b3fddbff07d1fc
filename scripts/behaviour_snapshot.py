"""Behaviour snapshot: the numbers a refactor must not move, hashed column by column.

A structural change promises no change of behaviour. This script runs the paper's figures
and a set of ``evaluate.py compare`` jobs on seeds 0-2 and writes every CSV cell they
produced (as printed, so equal text is equal bits), rows keyed by their identifying columns.
Timing columns and provenance (``decision_time_*``, ``wall_time_s``, ``config_sha256``,
versions) are left out; rows and columns that exist in only one of two snapshots are
reported, not failed, so that new report rows and columns do not hide a changed number.

    python scripts/behaviour_snapshot.py --out /tmp/snap_before.json
    # ... change the code ...
    python scripts/behaviour_snapshot.py --out /tmp/snap_after.json --against /tmp/snap_before.json

With ``--against`` it exits 1 and names every differing (file, column), else prints
``bitwise identical: <n> columns``. Run it from the repository root (it calls
``evaluate.py`` with the interpreter running it).
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
from pathlib import Path

SEEDS = ("0", "1", "2")
STEPS = "60"

# (name, evaluate.py compare arguments): every cost mode, a congested and a starved cell,
# a shared CPU, time control, delayed and noisy CSI with the causal schemes, the agents.
COMPARE_JOBS: tuple[tuple[str, tuple[str, ...]], ...] = (
    (
        "stationary",
        (
            "--scenario",
            "default",
            "--sweep",
            "bandwidth_hz=20e3,100e3,200e3,400e3",
            "--agents",
            "agents/trained/ppo_default_stationary",
        ),
    ),
    (
        "dynamic",
        (
            "--scenario",
            "default",
            "--cost-mode",
            "dynamic",
            "--agents",
            "agents/trained/ppo_default_dynamic",
        ),
    ),
    ("simulated", ("--scenario", "default", "--cost-mode", "simulated")),
    ("dense", ("--scenario", "dense", "--sweep", "bandwidth_hz=100e3,200e3")),
    ("shared_cpu", ("--scenario", "default", "--set", "cpu_mode=shared")),
    (
        "delay1",
        (
            "--scenario",
            "default",
            "--set",
            "csi_delay=1",
            "--schemes",
            "JointOptimal",
            "CertaintyEquivalent",
            "Predictive",
            "EqualShare",
            "Static5G",
        ),
    ),
    (
        "noise3",
        (
            "--scenario",
            "default",
            "--set",
            "csi_noise_std_db=3",
            "--schemes",
            "CertaintyEquivalent",
            "Predictive",
        ),
    ),
    ("vehicular", ("--scenario", "vehicular", "--cost-mode", "dynamic")),
)

SKIP_COLUMNS = {
    "decision_time_mean_s",
    "decision_time_p95_s",
    "decision_time_ms",  # the paper figures' timing column
    "wall_time_s",
    "config_sha256",
    "sc3env_version",
}
KEY_COLUMNS = ("policy", "scenario", "param", "value", "seed")


def _rows(path: Path) -> dict[str, dict[str, str]]:
    """Each row of a CSV by its identifying columns (``policy|scenario|param|value|seed``
    where present, else its position), timing and provenance columns left out."""
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    out: dict[str, dict[str, str]] = {}
    for i, r in enumerate(rows):
        keys = [c for c in KEY_COLUMNS if c in r]
        key = "|".join(r[c] for c in keys) if keys else str(i)
        out[key] = {c: v for c, v in r.items() if c not in SKIP_COLUMNS}
    return out


def snapshot(work: Path, *, compare_only: bool = False) -> dict[str, dict[str, dict[str, str]]]:
    py = sys.executable
    runs: list[tuple[str, list[str]]] = []
    if not compare_only:
        runs.append(
            ("paper", [py, "evaluate.py", "paper", "--out", str(work / "paper"), "--no-progress"])
        )
    for name, extra in COMPARE_JOBS:
        runs.append(
            (
                name,
                [
                    py,
                    "evaluate.py",
                    "compare",
                    "--out",
                    str(work / name),
                    "--seeds",
                    *SEEDS,
                    "--steps",
                    STEPS,
                    "--no-progress",
                    "--no-plots",
                    *extra,
                ],
            )
        )
    result: dict[str, dict[str, dict[str, str]]] = {}
    for name, cmd in runs:
        if not (work / name / ".done").exists():  # --work DIR: finished jobs are kept
            print(f"[snapshot] {name}", flush=True)
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
            (work / name / ".done").touch()
        for csv_path in sorted((work / name).glob("*.csv")):
            result[f"{name}/{csv_path.name}"] = _rows(csv_path)
    return result


def compare(now: dict, ref: dict) -> tuple[list[str], int]:
    """Differing ``file:row:column`` cells of the rows and columns both snapshots have
    (rows or columns only in one are printed as notes), and the number of cells compared."""
    problems, n = [], 0
    for f in sorted(set(ref) | set(now)):
        if f not in now or f not in ref:
            print(f"note: {f} only in {'reference' if f in ref else 'this run'}")
            continue
        only = set(ref[f]) ^ set(now[f])
        if only:
            print(f"note: {f}: {len(only)} rows only in one snapshot (e.g. {sorted(only)[0]})")
        for key in sorted(set(ref[f]) & set(now[f])):
            a, b = ref[f][key], now[f][key]
            for col in sorted(set(a) & set(b)):
                n += 1
                if a[col] != b[col]:
                    problems.append(f"{f}:{key}:{col}")
        cols = {c for r in ref[f].values() for c in r} ^ {c for r in now[f].values() for c in r}
        if cols:
            print(f"note: {f}: columns only in one snapshot: {sorted(cols)}")
    return problems, n


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="snapshot JSON to write")
    p.add_argument("--against", help="reference snapshot JSON to compare with")
    p.add_argument("--compare-only", action="store_true", help="skip the paper figures")
    p.add_argument("--work", help="keep the runs here (a rerun skips the finished ones)")
    args = p.parse_args()
    if args.work:
        snap = snapshot(Path(args.work), compare_only=args.compare_only)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            snap = snapshot(Path(tmp), compare_only=args.compare_only)
    Path(args.out).write_text(json.dumps(snap, indent=1, sort_keys=True) + "\n")
    if args.against:
        problems, n = compare(snap, json.loads(Path(args.against).read_text()))
        if problems:
            print(f"CHANGED: {len(problems)} of {n} cells: " + ", ".join(problems[:20]))
            return 1
        print(f"bitwise identical: {n} cells compared")
    return 0


if __name__ == "__main__":
    sys.exit(main())
