"""Figures of a simulation (matplotlib, Agg backend, PNG files).

* ``trajectories.png``: every method's paths on the map (paper Fig. 4);
* ``slots.png``: ETA slots before and after resolution (Fig. 3b, 3d);
* ``graphs.png``: G^c, G^p and G^t (Fig. 3c);
* ``profiles_<method>.png``: speed and acceleration over time;
* ``min_distance.png``: minimum clearance over time, per method.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from safetaxi.core.closed_loop import SimResult  # noqa: E402
from safetaxi.core.scenario import Scenario  # noqa: E402


def write_plots(scenario: Scenario, results: list[SimResult], out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    written = [_trajectories(scenario, results, out_dir / "trajectories.png")]
    if results and results[0].plans:
        written += [_slots(results[0], out_dir / "slots.png"), _graphs(results[0], out_dir / "graphs.png")]
    for r in results:
        written.append(_profiles(r, out_dir / f"profiles_{r.method}.png"))
    written.append(_min_distance(results, out_dir / "min_distance.png"))
    return written


def _trajectories(scenario, results, path):
    fig, axes = plt.subplots(1, max(len(results), 1), figsize=(5 * max(len(results), 1), 5), squeeze=False)
    for ax, r in zip(axes[0], results):
        for inter in scenario.intersections:
            ax.add_patch(plt.Circle(inter.center, inter.radius, color="0.85", zorder=0))
        for spec in scenario.aircraft:
            wp = np.array(spec.waypoints)
            ax.plot(wp[:, 0], wp[:, 1], "--", color="0.6", lw=0.8)
            xs = np.array(r.traces[spec.id].x)
            ax.plot(xs[:, 0], xs[:, 1], lw=1.6, label=spec.id)
            ax.plot(*xs[-1, :2], "o", ms=4)
        for oid, pos in r.obstacles.items():
            ax.plot(pos[:, 0], pos[:, 1], color="tab:orange", lw=2)
            ax.annotate("", xy=pos[-1], xytext=pos[max(len(pos) - 20, 0)], arrowprops=dict(arrowstyle="->", color="tab:orange"))
        ax.set_title(f"{r.method}: {r.outcome}")
        ax.set_aspect("equal")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _slots(result, path):
    plan = result.plans[0]
    res = plan.resolution
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.2), sharex=True)
    for ax, (a, b, title) in zip(axes, [(res.eta_in, res.eta_out, "ETA slots (before)"), (res.t_in, res.t_out, "resolved slots (after)")]):
        for k, ident in enumerate(plan.aircraft):
            ax.barh(k, b[k] - a[k], left=a[k], height=0.5)
        ax.set_yticks(range(len(plan.aircraft)), plan.aircraft)
        ax.set_title(f"{plan.intersection.id}: {title}")
        ax.set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _graphs(result, path):
    plan = result.plans[0]
    res = plan.resolution
    n = len(plan.aircraft)
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False) + np.pi / 2
    pos = np.column_stack([np.cos(ang), np.sin(ang)])
    fig, axes = plt.subplots(1, 3, figsize=(12, 4))
    for ax, (adj, title, directed) in zip(axes, [(res.conflict, "conflict graph G^c", False), (res.priority_graph, "priority graph G^p", True), (res.temporal_graph, "temporal advantage G^t", True)]):
        for i in range(n):
            for j in range(n):
                if adj[i, j] and (directed or i < j):
                    if directed:
                        ax.annotate("", xy=pos[j] * 0.85 + pos[i] * 0.15, xytext=pos[i] * 0.85 + pos[j] * 0.15, arrowprops=dict(arrowstyle="->"))
                    else:
                        ax.plot(*zip(pos[i], pos[j]), "k-", lw=1)
        for i, ident in enumerate(plan.aircraft):
            ax.text(*pos[i], ident, ha="center", va="center", bbox=dict(boxstyle="circle", fc="w"))
        ax.set_title(title)
        ax.set_xlim(-1.4, 1.4)
        ax.set_ylim(-1.4, 1.4)
        ax.set_aspect("equal")
        ax.axis("off")
    fig.suptitle("passing order v* = " + " -> ".join(plan.passing_order))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _profiles(r, path):
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for ident, tr in r.traces.items():
        t = np.array(tr.t)
        v = np.array(tr.x)[:, 3]
        axes[0].plot(t, v, label=ident)
        axes[1].plot(t[:-1], np.diff(v) / r.dt, label=ident)
    axes[0].set_ylabel("speed (m/s)")
    axes[1].set_ylabel("acceleration (m/s^2)")
    axes[1].set_xlabel("time (s)")
    axes[0].set_title(f"{r.method}: {r.outcome}")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _min_distance(results, path):
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for r in results:
        ax.plot(np.arange(len(r.min_clearance)) * r.dt, r.min_clearance, label=r.method)
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("minimum clearance (m)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
