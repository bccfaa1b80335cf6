"""Print the README's per-seed table from the metrics.json files of `continuum-bench eval` runs.

usage: python scripts/seeds_table.py [RUN_DIR ...]   (default: results/eval and results/eval_seed*)

Each RUN_DIR holds one eval run's metrics.json (`continuum-bench eval --controller node_mpc --tasks
all --seed S --out RUN_DIR`). One row per run, sorted by seed, then a row with the totals and their
95 % Wilson intervals. Obstacle and self-motion cells name every episode that missed its bars.
Last, how many seeds meet the benchmark's bars of a run (harness/metrics.py `RUN_BARS`, judged
from each run's summary) and what each seed that does not missed.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from continuum_bench.harness.metrics import judge_run, run_bars_text
from continuum_bench.harness.stats import wilson_interval


def _eps(m: dict, task: str) -> list[dict]:
    return [e for e in m["episodes"] if e["task"] == task]


def _miss(e: dict) -> str:
    if e["task"] == "self_motion":
        return f"{e['name']}: drift {1e3 * e['tip_drift_max_m']:.2f} mm, chatter {e['chatter_periods']}" + (
            ", contact" if e["contact"] else ""
        )
    px = max(e["shape_err_px"]["final_max"])
    return f"{e['name']} ends {px:.2f} px, {1e3 * e['tip_err_m']['final']:.2f} mm off" + (
        ", contact" if e["contact"] else ""
    )


TASKS_NEEDED = ("regulation", "tracking", "obstacle", "self_motion")


def complete(m: dict) -> bool:
    """True when the run has every task's episodes, each obstacle and self-motion one with its
    witness, instance record and a known clearance (a simulated run of `--tasks all`)."""
    if any(not _eps(m, t) for t in TASKS_NEEDED):
        return False
    return all(
        e.get("witness") and e.get("instance") and e.get("min_clearance_m") is not None
        for t in ("obstacle", "self_motion")
        for e in _eps(m, t)
    )


def row(m: dict) -> tuple[str, dict]:
    """One table row from a run's metrics.json (its `summary`, computed by harness/evaluate.py's
    `summarize`; the episodes only for the misses and the drift range), and the row's totals."""
    sm, summ = m["selfmodel"], m["summary"]
    reg, trk, ob, mo = (summ[t] for t in TASKS_NEEDED)
    count = {k: (summ[t]["passed"], summ[t]["episodes"]) for k, t in zip(("reg", "trk", "ob", "mo"), TASKS_NEEDED)}
    cells = [str(m["seed"]), f"{sm['shape']['one_step_mean_px']:.2f} px, {sm['tip']['one_step_mean_mm']:.2f} mm"]
    cells.append("{}/{}, {}/{}".format(*count["reg"], *count["trk"]))
    misses = "; ".join(_miss(e) for e in _eps(m, "obstacle") if not e["success"])
    cells.append(
        "**{}/{}** (closest {:.1f} mm{})".format(*count["ob"], ob["min_clearance_mm"], "; " + misses if misses else "")
    )
    drifts = [1e3 * e["tip_drift_max_m"] for e in _eps(m, "self_motion")]
    misses = "; ".join(_miss(e) for e in _eps(m, "self_motion") if not e["success"])
    cells.append(
        "**{}/{}** ".format(*count["mo"])
        + f"({min(drifts):.2f}–{max(drifts):.2f} mm, chatter ≤ {mo['worst_chatter_periods']}; "
        + f"closest {mo['min_clearance_mm']:.1f} mm"
        + (f"; {misses}" if misses else "")
        + ")"
    )
    w_ob, w_mo = ob["witness"], mo["witness"]
    ok = w_ob["within_bars"] == w_ob["instances"] and w_mo["within_bars"] == w_mo["instances"]
    cells.append(
        f"{'all' if ok else 'NOT all'} within bars: ≥ {w_ob['min_clearance_mm']:.1f} mm / "
        f"≤ {w_mo['worst_tip_drift_mm']:.2f} mm; {w_ob['draws_without_witness']} of {w_ob['draws']}, "
        f"{w_mo['draws_without_witness']} of {w_mo['draws']}"
    )
    totals = {**count, "contacts": ob["contacts"] + mo["contacts"], "chatter": mo["worst_chatter_periods"]}
    totals["witness_ok"] = ok
    return "| " + " | ".join(cells) + " |", totals


def _rate(p: int, n: int) -> str:
    lo, hi = wilson_interval(p, n)
    return f"{p}/{n} ({100 * lo:.0f}–{100 * hi:.0f} %)"


def main(argv: list[str]) -> int:
    dirs = [Path(a) for a in argv] or [Path("results/eval"), *sorted(Path("results").glob("eval_seed*"))]
    runs = {}
    for d in dirs:
        f = d / "metrics.json"
        if not f.is_file():
            continue
        m = json.loads(f.read_text())
        if m["controller"] != "node_mpc" or m["seed"] in runs:
            continue
        if not complete(m):
            print(f"skipped {f}: not a simulated run of every task with its witnesses", file=sys.stderr)
            continue
        runs[m["seed"]] = m
    if not runs:
        print("no node_mpc metrics.json found: run `continuum-bench eval --controller node_mpc --tasks all` first")
        return 2
    print(
        "| seed | self-models: one-step error | regulation, tracking | obstacle within the bars | "
        "self-motion within the bars (drift, chatter) | witnesses: obstacle clearance / self-motion drift, "
        "draws rejected |"
    )
    print("|---|---|---|---|---|---|")
    tot = {"reg": [0, 0], "trk": [0, 0], "ob": [0, 0], "mo": [0, 0], "contacts": 0, "chatter": 0, "witness_ok": True}
    for seed in sorted(runs):
        line, t = row(runs[seed])
        print(line)
        for k in ("reg", "trk", "ob", "mo"):
            tot[k][0] += t[k][0]
            tot[k][1] += t[k][1]
        tot["contacts"] += t["contacts"]
        tot["chatter"] = max(tot["chatter"], t["chatter"])
        tot["witness_ok"] &= t["witness_ok"]
    print(
        f"| all {len(runs)} | | {tot['reg'][0]}/{tot['reg'][1]}, {tot['trk'][0]}/{tot['trk'][1]} | "
        f"**{_rate(*tot['ob'])}** | **{_rate(*tot['mo'])}**, chatter ≤ {tot['chatter']} | "
        f"{'every' if tot['witness_ok'] else 'NOT every'} witness within its bars |"
    )
    print(f"\ncontacts in obstacle and self-motion episodes: {tot['contacts']}")
    verdicts = {seed: judge_run(runs[seed]["summary"]) for seed in sorted(runs)}
    met = sum(v["met"] for v in verdicts.values())
    print(f"seeds meeting the bars of a run (RUN_BARS): {_rate(met, len(verdicts))}")
    for seed, v in verdicts.items():
        if not v["met"]:
            print(f"  seed {seed}: {run_bars_text(v)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
