"""`ommatidia report`: every sequence x mode x seed, with its spread, next to the paper.

The paper's Table 2 (its full system, with drones) and Fig. 4 (static collaborative vs
single view) are what we compare against.  Every cell is the mean over the seeds with
the lowest and highest seed beside it: a mean of a few seeds hides a bad one.  Seeds
0-4 are the development seeds (every tracker setting was chosen on them), 5-9 held out;
the default runs both, so the table shows whether the choices carry over.  Runs are
independent processes' worth of work, so they are spread over a process pool.
"""

from __future__ import annotations

import json
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from drone_agent.viewpoints import DEFAULT_POLICY
from sim_bridge.site import load_site

from .pipeline import MODES, run_scene

SEQUENCES = ("street-sparse", "street-medium", "street-busy",
             "font-sparse", "font-medium", "font-busy")
#: Built-ins beyond the paper's six, in the order the tables list them.
EXTRA_SEQUENCES = ("street-crowd", "street-busy-mismatched")
#: The report's default seeds: 0-4 development, 5-9 held out (see the module docstring).
DEFAULT_SEEDS = tuple(range(10))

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


#: The tracking columns of a summary row: image-plane median, then ground plane (the
#: last: the percentage of its track-frames far from everyone, ``far_fp_fraction``).
COLUMNS = ("mota", "idf1", "motp", "ground mota", "ground idf1", "ground motp",
           "ground far tracks %")


def _tracking_row(result: dict) -> list[float]:
    """A run's :data:`COLUMNS`; NaN for the far tracks of a run saved before they were
    counted."""
    img = result["tracking"]["image_plane"]["median"]
    gnd = result["tracking"]["ground_plane"]
    return [img["mota"], img["idf1"], img["motp"], gnd["mota"], gnd["idf1"], gnd["motp"],
            100.0 * gnd.get("far_fp_fraction", np.nan)]


def spread(values) -> dict:
    """Mean, lowest and highest over the seeds (per column) and how many runs."""
    v = np.asarray(values, dtype=float)
    return {"mean": v.mean(axis=0).tolist(), "min": v.min(axis=0).tolist(),
            "max": v.max(axis=0).tolist(), "runs": len(v)}


def summarize(results: list[dict]) -> dict:
    """Per (scene, row): :func:`spread` of the image-plane median and the ground plane
    (:data:`COLUMNS`) over the seeds."""
    table: dict = {}
    for r in results:
        table.setdefault((r["scene"], _label_of(r)), []).append(_tracking_row(r))
    return {k: spread(v) for k, v in table.items()}


def _paired(results: list[dict], row: str, other: str):
    """(scene, run of ``row``, run of ``other``) for every seed that has both."""
    runs = {(r["scene"], _label_of(r), r["seed"]): r for r in results}
    for (scene, label, seed), r in runs.items():
        if label == row and (scene, other, seed) in runs:
            yield scene, r, runs[(scene, other, seed)]


def summarize_ratios(results: list[dict], row: str = "collaborative",
                     bound: str = "centralized") -> dict:
    """Per scene: :func:`spread` over the seeds of ``row``'s ground MOTA and IDF1 as a
    percentage of ``bound``'s on the same seed (same detections), for every ground rule
    the runs report (``ground_plane`` and, where present, ``ground_plane_raw``)."""
    table: dict = {}
    for scene, r, other in _paired(results, row, bound):
        for rule in ("ground_plane", "ground_plane_raw"):
            if rule in r["tracking"] and rule in other["tracking"]:
                ours, theirs = r["tracking"][rule], other["tracking"][rule]
                table.setdefault((scene, rule), []).append(
                    [_percent(ours[m], theirs[m]) for m in ("mota", "idf1")])
    return {k: spread(v) for k, v in table.items()}


def summarize_gains(results: list[dict], row: str = "collaborative",
                    baseline: str = "single-view") -> dict:
    """Per scene: :func:`spread` over the seeds of ``row``'s image-plane MOTA and IDF1
    minus ``baseline``'s on the same seed (the paper's Fig. 4: collaboration against
    single view)."""
    table: dict = {}
    for scene, r, other in _paired(results, row, baseline):
        ours, theirs = _tracking_row(r), _tracking_row(other)
        table.setdefault(scene, []).append([ours[0] - theirs[0], ours[1] - theirs[1]])
    return {k: spread(v) for k, v in table.items()}


def _percent(ours: float, theirs: float) -> float:
    return 100.0 * ours / theirs if theirs else float("nan")


def _cell(summary_row: dict, i: int) -> str:
    """'mean (min-max)', the mean alone for a single run, '-' where a run has no value."""
    mean, lo, hi = summary_row["mean"][i], summary_row["min"][i], summary_row["max"][i]
    if np.isnan(mean):
        return "-"
    return f"{mean:.1f}" if summary_row["runs"] == 1 else f"{mean:.1f} ({lo:.1f}-{hi:.1f})"


def _scene_order(scenes) -> list[str]:
    known = SEQUENCES + EXTRA_SEQUENCES
    return sorted(scenes, key=lambda s: (known.index(s) if s in known else len(known), s))


def row_label(mode: str, drones: int, policy: str = "") -> str:
    if policy == STATIC:
        return "static baseline (SC)"
    return f"{mode} + {drones} drones ({policy})" if drones else mode


def _label_of(result: dict) -> str:
    return row_label(result["mode"], result.get("flying", 0),
                     result.get("classification", {}).get("policy", "hover"))


def summarize_classification(results: list[dict]) -> dict:
    """Per (scene, row): :func:`spread` of (TC, P) over the runs, the mean time to
    classify everybody over the runs that got there (None if none did) and how many
    did."""
    table: dict = {}
    for r in results:
        c = r.get("classification")
        if c and c["tc"] is not None:
            table.setdefault((r["scene"], _label_of(r)), []).append(
                (c["tc"], c["p"], c["time_to_all_s"]))
    out = {}
    for key, rows in table.items():
        times = [t for _, _, t in rows if t is not None]
        out[key] = spread([(tc, p) for tc, p, _ in rows]) | {
            "time_to_all_s": float(np.mean(times)) if times else None, "reached": len(times)}
    return out


def classification_markdown(summary: dict) -> str:
    """TC / P table (Table 1 and Table 2's classification columns) beside the paper's."""
    if not summary:
        return ""
    scenes = _scene_order({k[0] for k in summary})
    lines = ["| sequence | cameras | seeds | TC | P | time to all (s) | runs all classified | "
             "paper TC / P (MC) | paper TC / P (SC) |", "|---|---|---|---|---|---|---|---|---|"]
    for s in scenes:
        for label in sorted(k[1] for k in summary if k[0] == s):
            v = summary[(s, label)]
            t = v["time_to_all_s"]
            mc = " / ".join(f"{x:.1f}" for x in PAPER_TC_P[s]) if s in PAPER_TC_P else ""
            sc = " / ".join(f"{x:.1f}" for x in PAPER_TABLE1_SC[s]) if s in PAPER_TABLE1_SC else ""
            lines.append(f"| {s} | {label} | {v['runs']} | {_cell(v, 0)} | {_cell(v, 1)} | "
                         f"{'' if t is None else f'{t:.1f}'} | {v['reached']} / {v['runs']} | "
                         f"{mc} | {sc} |")
    return "\n".join(lines)


def markdown(summary: dict) -> str:
    """The tracking table: each cell the mean over seeds and its range; "far %": the
    percentage of the ground-plane track-frames far from everyone (runaway trackers)."""
    scenes = _scene_order({k[0] for k in summary})
    lines = ["| sequence | mode | seeds | MOTA | IDF1 | MOTP | ground MOTA | ground IDF1 | "
             "ground far % | paper MOTA / IDF1 / MOTP |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    labels = list(MODES) + sorted({k[1] for k in summary} - set(MODES))
    for s in scenes:
        for m in labels:
            if (s, m) not in summary:
                continue
            v = summary[(s, m)]
            paper = PAPER_TABLE2.get(s) if m == "collaborative" else None
            ptxt = " / ".join(f"{x:.1f}" for x in paper) if paper else ""
            cells = " | ".join(_cell(v, i) for i in (0, 1, 2, 3, 4, 6))
            lines.append(f"| {s} | {m} | {v['runs']} | {cells} | {ptxt} |")
    return "\n".join(lines)


def gains_markdown(gains: dict) -> str:
    """Collaborative minus single view in the image plane (Fig. 4)."""
    if not gains:
        return ""
    lines = ["| sequence | seeds | collaborative - single-view MOTA | "
             "collaborative - single-view IDF1 |", "|---|---|---|---|"]
    for s in _scene_order(gains):
        v = gains[s]
        lines.append(f"| {s} | {v['runs']} | {_signed_cell(v, 0)} | {_signed_cell(v, 1)} |")
    return "\n".join(lines)


def _signed_cell(summary_row: dict, i: int) -> str:
    mean, lo, hi = summary_row["mean"][i], summary_row["min"][i], summary_row["max"][i]
    return f"{mean:+.1f}" if summary_row["runs"] == 1 else f"{mean:+.1f} ({lo:+.1f} to {hi:+.1f})"


def ratios_markdown(ratios: dict) -> str:
    """Collaborative as a percentage of centralized on the ground, per rule."""
    if not ratios:
        return ""
    lines = ["| sequence | ground rule | seeds | MOTA % of centralized | "
             "IDF1 % of centralized |", "|---|---|---|---|---|"]
    for s in _scene_order({k[0] for k in ratios}):
        for rule in ("ground_plane", "ground_plane_raw"):
            if (s, rule) in ratios:
                v = ratios[(s, rule)]
                lines.append(f"| {s} | {rule} | {v['runs']} | {_cell(v, 0)} | {_cell(v, 1)} |")
    return "\n".join(lines)


def main_report(seeds=DEFAULT_SEEDS, jobs: int = 2, json_path: str | None = None,
                scenes=SEQUENCES, drones: int = 0, policies=(DEFAULT_POLICY,),
                static_baseline: bool = False, modes=MODES) -> tuple[str, bool]:
    """The results tables (tracking, collaborative against centralized on the ground,
    classification; the failed runs, if any) and whether every run succeeded; ``modes``:
    the tracking modes to run (the drone and baseline rows are collaborative)."""
    from .cli import Progress

    def save(results: list[dict]) -> None:
        # rewritten after every run, via a temporary file, so an interrupted report keeps
        # what it has finished and the file is never half written
        path = Path(json_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".part")
        tmp.write_text(json.dumps(results, indent=1))
        tmp.replace(path)

    results, failures = run_grid(scenes, modes, seeds, jobs,
                                 Progress("report", unit="runs"), drones,
                                 save if json_path else None, policies, static_baseline)
    return tables(results, failures), not failures


def read_results(paths) -> list[dict]:
    """The runs saved by ``--json`` in each of ``paths``, pooled; a later file's run of the
    same scene, row and seed replaces an earlier one's."""
    pooled: dict = {}
    for path in paths:
        try:
            runs = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise ReportError(f"{path}: cannot read saved report runs ({exc})") from None
        if not isinstance(runs, list) or not all(isinstance(r, dict) and "scene" in r
                                                 and "tracking" in r for r in runs):
            raise ReportError(f"{path}: not a list of runs as `ommatidia report --json` "
                              f"writes them")
        pooled.update({(r["scene"], _label_of(r), r["seed"]): r for r in runs})
    return list(pooled.values())


class ReportError(ValueError):
    """A saved report file that cannot be read back."""


def tables(results: list[dict], failures: list[str] = ()) -> str:
    """Every table of a report's results (also for results read back from --json)."""
    parts = [markdown(summarize(results)), gains_markdown(summarize_gains(results)),
             ratios_markdown(summarize_ratios(results)),
             classification_markdown(summarize_classification(results))]
    text = "\n\n".join(p for p in parts if p)
    if failures:
        text += "\n\nfailed runs (not in the means):\n" + "\n".join(failures)
    return text
