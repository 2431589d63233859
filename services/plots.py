"""Bird's-eye view of a run: scene, cameras and their fields of view, ground-truth
paths and the network's tracks coloured by consensus id."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim_bridge.site import Site


def birds_eye(site: Site, truth_rows: list[tuple], track_rows: list[tuple], path: Path,
              title: str) -> Path:
    """Write the PNG and return its path."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon, Rectangle

    b = site.bounds
    aspect = (b.y_max - b.y_min) / (b.x_max - b.x_min)
    fig, ax = plt.subplots(figsize=(12, max(3.0, 12 * aspect + 1.0)), dpi=110)
    for r in site.walkable_rects():
        ax.add_patch(Rectangle((r[0], r[1]), r[2] - r[0], r[3] - r[1], color="0.93", lw=0))
    ax.add_patch(Rectangle((b.x_min, b.y_min), b.x_max - b.x_min, b.y_max - b.y_min,
                           fill=False, color="0.4", lw=1))
    for cam_id, cam in site.camera_models().items():
        fwd = cam.rotation[:2, 0] / max(np.linalg.norm(cam.rotation[:2, 0]), 1e-9)
        half = np.arctan2(cam.width / 2, cam.focal)
        reach = site.sensor.max_range_m
        wedge = [cam.position[:2]]
        for a in np.linspace(-half, half, 15):
            c, s = np.cos(a), np.sin(a)
            wedge.append(cam.position[:2] + reach * np.array([c * fwd[0] - s * fwd[1],
                                                              s * fwd[0] + c * fwd[1]]))
        ax.add_patch(Polygon(np.array(wedge), closed=True, alpha=0.08, color="tab:blue"))
        ax.plot(*cam.position[:2], "s", color="tab:blue")
        ax.annotate(cam_id, cam.position[:2], textcoords="offset points", xytext=(4, 4))
    for rows, style in ((truth_rows, dict(color="0.35", lw=2.5, alpha=0.5)), (track_rows, None)):
        if not rows:
            continue
        # ids stay integers: consensus ids do not survive a trip through float64
        ids = np.array([r[1] for r in rows], dtype=np.int64)
        arr = np.array([(r[0], 0.0, r[2], r[3]) for r in rows], dtype=float)
        cmap = plt.get_cmap("tab20")
        for k, i in enumerate(np.unique(ids)):
            pts = arr[ids == i]
            kw = style or dict(color=cmap(k % 20), lw=1.0, alpha=0.95)
            ax.plot(pts[:, 2], pts[:, 3], **kw)
    ax.set_xlim(b.x_min - 5, b.x_max + 5)
    ax.set_ylim(b.y_min - 5, b.y_max + 5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title + "  (grey: ground truth, colour: network tracks by consensus id)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
