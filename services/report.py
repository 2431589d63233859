"""`ommatidia report`: every sequence x mode x seed, averaged, next to the paper.

The paper's Table 2 (its full system, with drones) and Fig. 4 (static collaborative vs
single view) are what we compare against.  Runs are independent processes' worth of
work, so they are spread over a process pool.
"""

from __future__ import annotations

import json
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from drone_agent.viewpoints import DEFAULT_POLICY
from sim_bridge.site import load_site

from .pipeline import MODES, run_scene

SEQUENCES = ("street-sparse", "street-medium", "street-busy",
             "font-sparse", "font-medium", "font-busy")

#: Table 2 of the paper: MOTA, IDF1, MOTP (image plane, median over cameras).
PAPER_TABLE2 = {
    "street-sparse": (54.18, 48.34, 61.43), "street-medium": (43.62, 42.57, 60.45),
    "street-busy": (38.83, 42.52, 60.1), "font-sparse": (38.24, 41.0, 58.1),
    "font-medium": (47.22, 55.52, 59.0), "font-busy": (40.34, 47.96, 63.63),
}


#: Table 1 of the paper (Street): TC / P of the static baseline (SC) and of the two
#: mobile cameras (MC); Table 2's classification columns for every sequence (MC).
PAPER_TABLE1_SC = {"street-sparse": (75.0, 75.0), "street-medium": (80.0, 60.0),
                   "street-busy": (70.83, 58.33)}
PAPER_TC_P = {"street-sparse": (71.5, 64.3), "street-medium": (76.2, 66.7),
              "street-busy": (81.5, 74.1), "font-sparse": (100.0, 75.0),
              "font-medium": (93.3, 53.35), "font-busy": (72.73, 63.63)}


def _one(job: tuple[str, str, int, int, str]) -> dict:
    scene, mode, seed, drones, policy = job
    if policy == STATIC:
        rec = run_scene(load_site(scene), mode, seed, static_baseline=True)
    else:
        rec = run_scene(load_site(scene), mode, seed, drones=drones, policy=policy)
    return rec.summary() | {"flying": drones}


#: The policy name a static-baseline run's record carries (and the report's job tag).
STATIC = "static"


def run_grid(scenes, modes, seeds, jobs: int = 2, progress=None, drones: int = 0,
             on_result=None, policies=(DEFAULT_POLICY,), static_baseline: bool = False
             ) -> tuple[list[dict], list[str]]:
    """Every scene x mode x seed; with ``drones``, also collaborative with that many
    drones flying under each of ``policies`` on the scenes that have them; with
    ``static_baseline``, also the static baseline (SC) where the site defines one.

    Returns the results (in grid order) and one line per run that failed: a run that
    raises is reported and the others go on, so hours of work are never lost to one.
    ``on_result(results so far)`` is called as each run finishes."""
    grid = [(s, m, k, 0, "") for s in scenes for m in modes for k in seeds]
    if drones:
        grid += [(s, "collaborative", k, drones, p) for p in policies for s in scenes
                 if len(load_site(s).drones) >= drones for k in seeds]
    if static_baseline:
        grid += [(s, "collaborative", k, 0, STATIC) for s in scenes
                 if load_site(s).baseline_cameras for k in seeds]
    done: dict[int, dict] = {}
    failures = []
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = {pool.submit(_one, job): i for i, job in enumerate(grid)}
        for count, future in enumerate(as_completed(futures), 1):
            i = futures[future]
            try:
                done[i] = future.result()
            except Exception as exc:  # noqa: BLE001 - any failure of one run is reported
                scene, mode, seed, flying, policy = grid[i]
                failures.append(f"{row_label(mode, flying, policy)} {scene} seed {seed}: "
                                f"{type(exc).__name__}: {exc}")
            if on_result:
                on_result([done[k] for k in sorted(done)])
            if progress:
                progress(count, len(grid))
    return [done[k] for k in sorted(done)], failures


def summarize(results: list[dict]) -> dict:
    """Mean over seeds per (scene, mode) of the image-plane median and ground plane."""
    table: dict = {}
    for r in results:
        key = (r["scene"], _label_of(r))
        img = r["tracking"]["image_plane"]["median"]
        gnd = r["tracking"]["ground_plane"]
        table.setdefault(key, []).append(
            [img["mota"], img["idf1"], img["motp"], gnd["mota"], gnd["idf1"], gnd["motp"]])
    return {k: np.mean(v, axis=0).tolist() + [len(v)] for k, v in table.items()}


def row_label(mode: str, drones: int, policy: str = "") -> str:
    if policy == STATIC:
        return "static baseline (SC)"
    return f"{mode} + {drones} drones ({policy})" if drones else mode


def _label_of(result: dict) -> str:
    return row_label(result["mode"], result.get("flying", 0),
                     result.get("classification", {}).get("policy", "hover"))


def summarize_classification(results: list[dict]) -> dict:
    """Per (scene, row): mean TC, mean P, mean time to classify everybody over the runs
    that got there, how many did, and how many runs."""
    table: dict = {}
    for r in results:
        c = r.get("classification")
        if c and c["tc"] is not None:
            table.setdefault((r["scene"], _label_of(r)), []).append(
                (c["tc"], c["p"], c["time_to_all_s"]))
    out = {}
    for key, rows in table.items():
        times = [t for _, _, t in rows if t is not None]
        out[key] = (float(np.mean([r[0] for r in rows])), float(np.mean([r[1] for r in rows])),
                    float(np.mean(times)) if times else None, len(times), len(rows))
    return out


def classification_markdown(summary: dict) -> str:
    """TC / P table (Table 1 and Table 2's classification columns) beside the paper's."""
    if not summary:
        return ""
    scenes = sorted({k[0] for k in summary}, key=lambda s: (SEQUENCES + (s,)).index(s))
    lines = ["| sequence | cameras | TC | P | time to all (s) | runs all classified | "
             "paper TC / P (MC) | paper TC / P (SC) |", "|---|---|---|---|---|---|---|---|"]
    for s in scenes:
        for label in sorted(k[1] for k in summary if k[0] == s):
            tc, p, t, reached, runs = summary[(s, label)]
            mc = " / ".join(f"{x:.1f}" for x in PAPER_TC_P[s]) if s in PAPER_TC_P else ""
            sc = " / ".join(f"{x:.1f}" for x in PAPER_TABLE1_SC[s]) if s in PAPER_TABLE1_SC else ""
            lines.append(f"| {s} | {label} | {tc:.1f} | {p:.1f} | "
                         f"{'' if t is None else f'{t:.1f}'} | {reached} / {runs} | {mc} | {sc} |")
    return "\n".join(lines)


def markdown(summary: dict) -> str:
    scenes = sorted({k[0] for k in summary}, key=lambda s: (SEQUENCES + (s,)).index(s))
    lines = ["| sequence | mode | MOTA | IDF1 | MOTP | ground MOTA | ground IDF1 | paper MOTA / IDF1 / MOTP |",
             "|---|---|---|---|---|---|---|---|"]
    labels = list(MODES) + sorted({k[1] for k in summary} - set(MODES))
    for s in scenes:
        for m in labels:
            if (s, m) not in summary:
                continue
            v = summary[(s, m)]
            paper = PAPER_TABLE2.get(s) if m == "collaborative" else None
            ptxt = " / ".join(f"{x:.1f}" for x in paper) if paper else ""
            lines.append(f"| {s} | {m} | {v[0]:.1f} | {v[1]:.1f} | {v[2]:.1f} | {v[3]:.1f} | "
                         f"{v[4]:.1f} | {ptxt} |")
    return "\n".join(lines)


def main_report(seeds: int, jobs: int, json_path: str | None, scenes=SEQUENCES,
                drones: int = 0, policies=(DEFAULT_POLICY,), static_baseline: bool = False
                ) -> tuple[str, bool]:
    """The results table (and the failed runs, if any) and whether every run succeeded."""
    from .cli import Progress

    def save(results: list[dict]) -> None:
        # rewritten after every run, via a temporary file, so an interrupted report keeps
        # what it has finished and the file is never half written
        path = Path(json_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".part")
        tmp.write_text(json.dumps(results, indent=1))
        tmp.replace(path)

    results, failures = run_grid(scenes, MODES, range(seeds), jobs,
                                 Progress("report", unit="runs"), drones,
                                 save if json_path else None, policies, static_baseline)
    table = markdown(summarize(results))
    classification = classification_markdown(summarize_classification(results))
    if classification:
        table += "\n\n" + classification
    if failures:
        table += "\n\nfailed runs (not in the means):\n" + "\n".join(failures)
    return table, not failures


if __name__ == "__main__":
    text, ok = main_report(int(sys.argv[1]) if len(sys.argv) > 1 else 5, 2, None)
    print(text)
    sys.exit(0 if ok else 1)
