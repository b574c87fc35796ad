"""Growth / CWSI over time per plant: one PNG per plant, one panel per trait, from the catalogue."""

from __future__ import annotations

import datetime as dt
from collections import defaultdict
from pathlib import Path
from typing import Any

from host.runs import file_safe

# what a grower looks at first, when the plant has it; any other trait can be asked for by name
DEFAULT_TRAITS = (
    "height_above_rim_m",
    "height_above_turntable_m",
    "width_m",
    "convex_hull_volume_m3",
    "volume_m3",
    "canopy_cwsi",
    "mean_canopy_cwsi",
)


def _when(text: str) -> dt.datetime:
    return dt.datetime.strptime(text, "%Y-%m-%dT%H:%M:%S.%fZ").replace(tzinfo=dt.UTC)


def series_by_plant(rows: list[dict[str, Any]], traits: tuple[str, ...]) -> dict[str, dict[str, list[dict]]]:
    """plant -> trait -> rows in time order (rows without a plant id cannot be followed over time)."""
    out: dict[str, dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        if r["plant_id"] is not None and r["trait"] in traits and r["value"] is not None:
            out[r["plant_id"]][r["trait"]].append(r)
    return {p: {t: sorted(v, key=lambda r: r["time_utc"]) for t, v in ts.items()} for p, ts in out.items()}


def plot_plant(plant: str, series: dict[str, list[dict]], out_dir: Path, missing: int = 0) -> Path:
    """One PNG: a panel per trait, trustworthy values filled, untrustworthy ones hollow and labelled."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.dates as mdates
    import matplotlib.pyplot as plt

    names = [t for t in DEFAULT_TRAITS if t in series] + sorted(t for t in series if t not in DEFAULT_TRAITS)
    fig, axes = plt.subplots(len(names), 1, figsize=(7, 2.4 * len(names)), sharex=True, squeeze=False)
    for ax, trait in zip(axes[:, 0], names, strict=True):
        rows = series[trait]
        times = [_when(r["time_utc"]) for r in rows]
        values = [r["value"] for r in rows]
        ax.plot(times, values, "-", color="tab:green" if "cwsi" not in trait else "tab:blue", alpha=0.6)
        good = [(t, v) for t, v, r in zip(times, values, rows, strict=True) if r["trustworthy"]]
        bad = [(t, v) for t, v, r in zip(times, values, rows, strict=True) if not r["trustworthy"]]
        if good:
            ax.plot(*zip(*good, strict=True), "o", color="black", label="trustworthy")
        if bad:
            ax.plot(*zip(*bad, strict=True), "o", mfc="none", color="tab:red", label="not trustworthy")
        ax.set_ylabel(f"{trait}\n[{rows[0]['unit']}]", fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    axes[-1, 0].xaxis.set_major_formatter(mdates.DateFormatter("%m-%d %H:%M"))
    fig.autofmt_xdate()
    runs = len({(r["rig"], r["run_id"]) for rows in series.values() for r in rows})
    gaps = f"; {missing} more without a finite value (failed checks)" if missing else ""
    fig.suptitle(f"plant {plant}: {runs} runs{gaps}", fontsize=10)
    fig.tight_layout()
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"plant_{file_safe(plant)}.png"
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)
    return path


def plot_plants(
    rows: list[dict[str, Any]], out_dir: Path, traits: tuple[str, ...] = DEFAULT_TRAITS
) -> list[Path]:
    paths = []
    for plant, series in sorted(series_by_plant(rows, traits).items()):
        plotted = {(r["rig"], r["run_id"]) for ts in series.values() for r in ts}
        seen = {(r["rig"], r["run_id"]) for r in rows if r["plant_id"] == plant and r["trait"] in traits}
        paths.append(plot_plant(plant, series, Path(out_dir), missing=len(seen - plotted)))
    return paths
