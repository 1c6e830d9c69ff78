"""The pictures a reader of the paper expects of a run (its Figures 7-10), as PNG files."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Circle, Rectangle

from sim.scenario import Scenario

__all__ = ["write_plots"]


def _rows(values, width: int) -> np.ndarray:
    return np.array([np.full(width, np.nan) if v is None else np.asarray(v, dtype=float)[:width] for v in values])


def _obstacles(ax, scenario: Scenario, plane: str) -> None:
    for o in scenario.obstacles:
        x, y, z = o.center_m
        if o.kind == "box":
            sx, sy, sz = o.size_m
        elif o.kind == "cylinder":
            sx = sy = 2 * o.radius_m
            sz = o.height_m
        else:
            continue
        if plane == "xy":
            patch = (
                Circle((x, y), sx / 2, color="0.4", alpha=0.6)
                if o.kind == "cylinder"
                else Rectangle((x - sx / 2, y - sy / 2), sx, sy, angle=0.0, color="0.4", alpha=0.6)
            )
        else:
            patch = Rectangle((x - sx / 2, z - sz / 2), sx, sz, color="0.4", alpha=0.6)
        ax.add_patch(patch)


def write_plots(out_dir, *, scenario: Scenario, log) -> list[str]:
    """Write trajectory (top and side), cloud and time-series figures; return their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = np.asarray(log.t_s)
    truth = _rows(log.truth, 12)
    ref = _rows(log.reference, 4)
    est = _rows(log.estimate, 12)
    u = _rows(log.u, 4)
    wps = np.array(scenario.waypoints_m)
    start = np.array(scenario.start_m)
    paths = []

    fig, axes = plt.subplots(1, 2, figsize=(13, 5))
    for ax, (i, j, plane, label) in zip(axes, ((0, 1, "xy", "y [m]"), (0, 2, "xz", "z [m]")), strict=True):
        _obstacles(ax, scenario, plane)
        ax.plot(truth[:, i], truth[:, j], "b-", lw=2.0, label="ROV (true)")
        ax.plot(ref[:, i], ref[:, j], "r--", lw=1, label="planner command")
        ax.plot(wps[:, i], wps[:, j], "ro", ms=7, label="waypoints")
        ax.plot(start[i], start[j], "go", ms=9, label="start")
        ax.set_xlabel("x [m]")
        ax.set_ylabel(label)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
    axes[0].set_title("from above")
    axes[1].set_title("from the side")
    axes[0].legend(loc="best", fontsize=8)
    fig.tight_layout()
    paths.append(str(out / "trajectory.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    cloud = getattr(log, "cloud", None)
    if cloud is not None and len(cloud):
        pts = np.asarray(cloud.points_m)
        if len(pts) > 60000:
            pts = pts[np.random.default_rng(0).choice(len(pts), 60000, replace=False)]
        fig = plt.figure(figsize=(9, 6))
        ax = fig.add_subplot(projection="3d")
        sc = ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=pts[:, 2], cmap="viridis", s=0.5)
        ax.plot(truth[:, 0], truth[:, 1], truth[:, 2], "r-", lw=1)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
        ax.set_title(f"sonar cloud, {len(cloud)} points, coloured by depth")
        fig.colorbar(sc, ax=ax, shrink=0.6, label="z [m]")
        paths.append(str(out / "cloud.png"))
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)

    fig, axes = plt.subplots(4, 1, figsize=(11, 11), sharex=True)
    names = ("x", "y", "z", "psi")
    for k, name in enumerate(names):
        idx = k if k < 3 else 5
        axes[0].plot(
            t,
            truth[:, idx] if k < 3 else np.degrees(truth[:, idx]) / 10,
            label=f"{name}" + (" [deg/10]" if k == 3 else " [m]"),
        )
    for k in range(3):
        axes[0].plot(t, ref[:, k], "--", lw=0.8, color="k")
    axes[0].set_ylabel("position, reference (dashed)")
    axes[0].legend(fontsize=8, ncol=4)
    speed = np.linalg.norm(truth[:, 6:9], axis=1)
    for k, name in enumerate(("u", "v", "w")):
        axes[1].plot(t, truth[:, 6 + k], label=name)
    axes[1].plot(t, speed, "k", lw=1, label="speed")
    axes[1].set_ylabel("velocity [m/s]")
    axes[1].legend(fontsize=8, ncol=4)
    err = ref[:, :3] - est[:, :3]
    for k, name in enumerate(("x", "y", "z")):
        axes[2].plot(t, err[:, k], label=f"e_{name}")
    yaw_err = np.degrees((ref[:, 3] - est[:, 5] + math.pi) % (2 * math.pi) - math.pi)
    axes[2].plot(t, yaw_err / 10, label="e_psi [deg/10]")
    axes[2].set_ylabel("command - odometry [m]")
    axes[2].legend(fontsize=8, ncol=4)
    for k in range(4):
        axes[3].plot(t, u[:, k], label=f"u{k + 1}")
    axes[3].set_ylabel("control input [N, N m]")
    axes[3].set_xlabel("t [s]")
    axes[3].legend(fontsize=8, ncol=4)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(str(out / "timeseries.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths
