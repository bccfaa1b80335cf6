"""`continuum-bench bench sweep`: cells per hour of one small grid with 1, 2, ... workers (embedded Ray)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path


def bench_sweep(
    n_cells: int = 8,
    workers: tuple[int, ...] = (1, 2),
    controller: str = "oracle",
    episodes: int = 1,
    duration_s: float = 10.0,
    first_seed: int = 0,
    out_dir: str = "results/bench_sweep",
    cache_dir: str = "results/cache",
    log=print,
) -> dict:
    """Run the same grid (seeds first_seed.. × `controller` × one regulation task, nominal) once per worker count.

    Each run starts from an empty folder `out_dir/wN` (replaced) on a fresh embedded Ray with N CPUs.
    The time is from the first submission to the last result (harness/sweep.py `run_sweep`'s
    `schedule_wall_s`): worker start-up (imports, GL contexts) is in it, Ray's own start-up is not.

    Returns:
        {"runs": [{"workers", "cells", "wall_s", "cells_per_hour", "speedup", "mean_cell_s", "mean_cell_cpu_s",
         "ok"}] (a mean cell wall time well above its CPU time: the cells waited for a core),
         "cpus": os.cpu_count(), "load_before" and "load_after": os.getloadavg() (1, 5, 15 min)}: a
        load above the workers' own says other jobs shared the cores and the speed-up is not the machine's.
    Raises:
        ValueError: no worker counts, or a count < 1; `out_dir/wN` holds something not from this benchmark.
    """
    from continuum_bench.harness.sweep import Execution, run_sweep
    from continuum_bench.harness.sweep_spec import SweepSpec

    if not workers or min(workers) < 1:
        raise ValueError(f"worker counts must be >= 1, got {list(workers)}")
    load = [round(x, 2) for x in os.getloadavg()]
    runs = []
    for w in workers:
        out = Path(out_dir) / f"w{w}"
        if out.exists():
            if not (out / "sweep.json").exists():
                raise ValueError(f"{out} exists and is not a sweep folder; choose another --out")
            shutil.rmtree(out)
        spec = SweepSpec(
            seeds=tuple(range(first_seed, first_seed + n_cells)),
            controllers=(controller,),
            tasks=("regulation",),
            episodes={"regulation": episodes},
            task_config={"regulation_duration_s": duration_s},
            out_dir=str(out),
            cache_dir=cache_dir,
        )
        log(f"bench sweep: {n_cells} cells with {w} worker(s) ...")
        res = run_sweep(spec, Execution(workers=w, progress_interval_s=60.0), log=log)
        cells = [json.loads(p.read_text()) for p in sorted((out / "cells").glob("*.json"))]
        walls = [c.get("wall_s", 0.0) for c in cells if c.get("status") == "ok"]
        cpus = [c.get("cpu_s", 0.0) for c in cells if c.get("status") == "ok"]
        runs.append(
            {
                "workers": w,
                "cells": res["cells"],
                "ok": res["ok"],
                "wall_s": res["schedule_wall_s"],
                "cells_per_hour": 3600.0 * res["ok"] / res["schedule_wall_s"],
                "mean_cell_s": sum(walls) / len(walls) if walls else float("nan"),
                "mean_cell_cpu_s": sum(cpus) / len(cpus) if cpus else float("nan"),
            }
        )
    for r in runs:
        r["speedup"] = r["cells_per_hour"] / runs[0]["cells_per_hour"]
    after = [round(x, 2) for x in os.getloadavg()]
    return {"runs": runs, "cpus": os.cpu_count(), "load_before": load, "load_after": after}
