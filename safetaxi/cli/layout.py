"""``safetaxi layout check|show``: an airport layout file (GeoJSON of OpenStreetMap aeroway
tagging) checked, summarised, and drawn to scale (``--plot``, matplotlib PNG)."""
from __future__ import annotations

from pathlib import Path

from safetaxi.core.airfield import HOLDING, STAND
from safetaxi.core.taxiway_graph import TaxiwayGraph
from safetaxi.files.airport_geojson import LayoutSummary


def summary(s: LayoutSummary, graph: TaxiwayGraph) -> str:
    af = s.airfield
    kinds = [w.kind for w in af.ways]
    lines = [
        f"layout {af.name!r}: origin {af.origin[0]:.6f} deg N, {af.origin[1]:.6f} deg E, {af.origin[2]:.1f} m "
        f"(WGS-84); scale {af.scale:g} (ENU m per m on the ground)",
        f"  {kinds.count('taxiway')} taxiways, {kinds.count('taxilane')} taxilanes, {kinds.count('runway')} runways, "
        f"{len(af.aprons)} aprons; {sum(s.kind == STAND for s in af.spots)} stands "
        f"({kinds.count(STAND)} mapped as a lead-in line), "
        f"{sum(s.kind == HOLDING for s in af.spots)} holding positions; {len(graph.junctions)} junctions; "
        f"{s.skipped} features skipped",
    ]
    return "\n".join(lines)


def details(graph: TaxiwayGraph, aircraft_radius: float, separation: float) -> str:
    af = graph.airfield
    lines = ["stands and holding positions (ENU m):"]
    for sp in af.spots:
        lines.append(f"  {sp.kind:<17} {sp.ref:<16} ({sp.position[0]:9.2f}, {sp.position[1]:9.2f})")
    lines.append(f"junctions (conflict zone radius for an aircraft of radius {aircraft_radius:g} m, "
                 f"separation {separation:g} m):")
    for n in graph.junctions:
        p = graph.pos[n]
        lines.append(f"  {graph.junction_name[n]:<34} ({p[0]:9.2f}, {p[1]:9.2f})  r = "
                     f"{graph.zone_radius(n, aircraft_radius, separation):.2f} m")
    one = sorted({d["ref"] for u, v, d in graph.edges() if not graph.graph.has_edge(v, u)})
    lines.append(f"one-way: {', '.join(one) if one else 'none'}")
    return "\n".join(lines)


def plot(graph: TaxiwayGraph, path: Path, aircraft_radius: float, separation: float) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    af = graph.airfield
    fig, ax = plt.subplots(figsize=(9, 9))
    for a in af.aprons:
        ring = np.array(a.ring)
        ax.fill(ring[:, 0], ring[:, 1], color="0.93", zorder=0)
    for w in af.ways:
        pts = np.array(w.points)
        if w.kind == "runway":
            ax.plot(pts[:, 0], pts[:, 1], color="0.35", lw=3, solid_capstyle="butt", zorder=1)
            for end, label in zip((pts[0], pts[-1]), w.ref.split("/") if "/" in w.ref else (w.ref, w.ref)):
                ax.annotate(label, end, fontsize=8, color="0.2")
            continue
        ax.plot(pts[:, 0], pts[:, 1], color="#d4a017" if w.kind == "taxiway" else "#8a6d0b", lw=1.5, zorder=2)
        mid = pts[len(pts) // 2] if len(pts) > 2 else pts.mean(axis=0)
        ax.annotate(w.ref + (" (one-way)" if w.oneway else ""), mid, fontsize=7, color="#5a4700")
    for n in graph.junctions:
        ax.add_patch(plt.Circle(graph.pos[n], graph.zone_radius(n, aircraft_radius, separation), fill=False,
                                ec="tab:red", lw=0.8, zorder=3))
    for sp in af.spots:
        style = ("s", "tab:blue") if sp.kind == STAND else ("_", "tab:red")
        ax.plot(*sp.position, marker=style[0], color=style[1], ms=8, mew=2, zorder=4)
        ax.annotate(sp.ref, sp.position, fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"{af.name} (ENU, scale {af.scale:g})")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


__all__ = ["summary", "details", "plot"]
