"""The cost-frontier figures: success against each cost axis per case, the fixed envelope drawn, labels apart.

One figure per (task, condition), four panels: success against policy calls per episode (the headline
axis), NFE per episode, policy calls per 100 control steps, and mean N_exec (with the random-length null
curve). Every point carries its Wilson 95 % interval. Fixed horizons are labelled by N and joined as the
frontier (the upper envelope, straight on the log axis, flat beyond the costliest envelope point, dotted
where extrapolated below the cheapest); every other method is a number, keyed on the right with its
frontier gap. Labels are placed by :func:`place_labels` so that no two overlap.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dvac.bench.analysis.frontier import AXIS_LABELS
from dvac.bench.analysis.run import Run, unique
from dvac.bench.analysis.summary import case_key, case_title
from dvac.bench.report.canvas import new_figure, no_data, plain_log_ticks, safe_name, save
from dvac.execution import FIXED, ORACLE, kind_role

__all__ = ["KIND_COLORS", "kind_color", "place_labels", "frontier_figure", "write_frontier_figures"]

KIND_COLORS = {"fixed": "#4c72b0", "dvac": "#dd8452", "random": "#55a868", "oracle": "#c44e52", "other": "#8172b3"}
"""Point colour by strategy kind (every kind of the oracle role shares one; unknown kinds are "other")."""
_ROW_FIELD = {"calls": "replans_mean", "nfe": "nfe_mean", "calls_per_100_steps": "calls_per_100_steps",
              "n_exec": "exec_len_mean"}
_PANELS = (("calls", 0, 0), ("nfe", 0, 1), ("calls_per_100_steps", 1, 0), ("n_exec", 1, 1))


def kind_color(kind: str) -> str:
    """The point colour of a strategy kind (see :data:`KIND_COLORS`)."""
    if kind_role(kind) == ORACLE:
        return KIND_COLORS["oracle"]
    return KIND_COLORS.get(kind, KIND_COLORS["other"])


def _overlaps(a: tuple[float, float, float, float], b: tuple[float, float, float, float], pad: float) -> bool:
    return a[0] < b[2] + pad and b[0] < a[2] + pad and a[1] < b[3] + pad and b[1] < a[3] + pad


def place_labels(ax: Any, points: Sequence[tuple[float, float]], labels: Sequence[str], *, fontsize: float = 7,
                 colors: Sequence[str] | None = None, pad_px: float = 1.0, marker_px: float = 3.5) -> list[Any]:
    """Annotate data points with labels that do not overlap one another (greedy, in pixel space).

    Points are taken bottom to top; each label starts just right of (or, near the right edge, left of) its
    point and moves up past every label and marker it would overlap, or down when going up would leave the
    axes. A
    label moved away from its point gets a thin leader line. Call this after everything else is drawn and the
    axes limits are set: the first call draws the figure once and freezes its layout (labels stay out of it).

    Args:
        ax: the axes. points: ``(x, y)`` in data coordinates. labels: one text per point.
        fontsize: label size in points. colors: one text colour per point (default black).
        pad_px: minimum gap between two labels in pixels. marker_px: half-size of the box around each
            point that labels keep clear of.

    Returns:
        The annotation artists, in the order of ``points``.
    """
    from matplotlib.layout_engine import PlaceHolderLayoutEngine

    fig = ax.figure
    engine = fig.get_layout_engine()
    if engine is not None and not isinstance(engine, PlaceHolderLayoutEngine):
        fig.draw_without_rendering()  # runs the layout engine once: pixel positions are final from here on
        fig.set_layout_engine("none")
    renderer = fig.canvas.get_renderer()
    box = ax.get_window_extent(renderer)
    pixels = ax.transData.transform(np.asarray(points, dtype=np.float64).reshape(-1, 2))
    r = marker_px
    markers = [(px - r, py - r, px + r, py + r) for px, py in pixels]
    placed: list[tuple[float, float, float, float]] = []
    out: list[Any] = [None] * len(labels)
    for i in np.argsort(pixels[:, 1], kind="stable"):
        probe = ax.text(0, 0, labels[i], fontsize=fontsize)
        extent = probe.get_window_extent(renderer)
        probe.remove()
        w, h = extent.width, extent.height
        px, py = pixels[i]
        x0 = px + 4 if px + 4 + w <= box.x1 else px - 4 - w

        def settle(y: float, step_up: bool, x0: float = x0, w: float = w, h: float = h) -> float:
            for _ in range(len(placed) + len(markers) + 1):
                hits = [b for b in placed + markers if _overlaps((x0, y, x0 + w, y + h), b, pad_px)]
                if not hits:
                    break
                y = max(b[3] for b in hits) + pad_px + 0.5 if step_up else min(b[1] for b in hits) - h - pad_px - 0.5
            return y

        y = settle(py + 2, True)
        if y + h > box.y1:
            down = settle(py - 2 - h, False)
            y = down if down >= box.y0 else y
        placed.append((x0, y, x0 + w, y + h))
        moved = abs(y - (py + 2)) > h
        ann = ax.annotate(labels[i], points[i], xytext=(x0 - px, y - py), textcoords="offset pixels",
                          fontsize=fontsize, color=(colors[i] if colors else "black"), va="bottom", ha="left",
                          annotation_clip=False,
                          arrowprops={"arrowstyle": "-", "lw": 0.5, "color": "0.5"} if moved else None)
        ann.set_in_layout(False)
        out[i] = ann
    return out


def _finite_positive(x: Any) -> bool:
    return x is not None and math.isfinite(float(x)) and float(x) > 0


def _draw_envelope(ax: Any, curve: Mapping[str, Any], color: str) -> None:
    """The frontier on one axis: envelope points joined, flat to the right, dotted (extrapolated) to the left."""
    by_name = {p["method"]: p for p in curve["fixed_points"]}
    env = [by_name[m] for m in curve["envelope"] if _finite_positive(by_name[m]["cost"])]
    if not env:
        return
    xs, ys = [p["cost"] for p in env], [p["success"] for p in env]
    lo, hi = ax.get_xlim()
    ax.plot(xs, ys, "-", color=color, lw=1.6, zorder=1, label="fixed frontier (envelope)")
    ax.plot([xs[-1], hi], [ys[-1], ys[-1]], "--", color=color, lw=1.0, zorder=1)
    ax.plot([lo, xs[0]], [ys[0], ys[0]], ":", color=color, lw=1.0, zorder=1, label="below cheapest: extrapolated")
    ax.set_xlim(lo, hi)


def frontier_figure(run: Run, summary: Mapping[str, Any], case: Mapping[str, Any]) -> tuple[Any, list[Any]]:
    """The figure of one case (see the module docstring) and its label artists (every panel's)."""
    rows = [r for r in summary["rows"] if case_key(r) == case_key(case)]
    others = [m for m in unique(r["method"] for r in summary["rows"]) if run.method_kind(m) != "fixed"]
    number = {m: i + 1 for i, m in enumerate(others)}  # the same number for a method in every case
    fig, axes = new_figure(2, 3, width_ratios=[1, 1, 0.62])
    key_ax = axes[0, 2]
    axes[1, 2].remove()
    pending = []  # (axes, points, texts, colors): labelled once the layout is final
    for axis, i, j in _PANELS:
        ax = axes[i, j]
        points, texts, colors = [], [], []
        groups: dict[tuple[str, bool], list[tuple[float, float, float, float]]] = {}  # one errorbar call each
        for r in rows:
            x = r.get(_ROW_FIELD[axis])
            if not _finite_positive(x):
                continue
            kind = r.get("kind") or run.method_kind(r["method"])
            color = kind_color(kind)
            lo, hi = r["success_ci95"]
            on_env = kind_role(kind) != FIXED or axis == "n_exec" or r["method"] in set(case["curves"][axis]["envelope"])
            groups.setdefault((color, on_env), []).append((float(x), r["success_rate"], r["success_rate"] - lo,
                                                           hi - r["success_rate"]))
            points.append((float(x), r["success_rate"]))
            if kind_role(kind) == FIXED:
                n = run.strategy(r["method"]).get("n")
                texts.append(f"N={n}" if n is not None else r["method"])
            else:
                texts.append(str(number[r["method"]]))
            colors.append(color)
        for (color, filled), values in groups.items():
            x, y, down, up = (np.array(v) for v in zip(*values, strict=True))
            ax.errorbar(x, y, yerr=[down, up], fmt="o", ms=4, color=color, mfc=color if filled else "white",
                        capsize=2, lw=0.8, zorder=3)
        if not points:
            no_data(ax)
            continue
        ax.set_xscale("log")
        plain_log_ticks(ax.xaxis)
        xs = [p[0] for p in points]
        ax.set_xlim(min(xs) / 1.5, max(xs) * 1.5)
        ax.set_ylim(-0.05, 1.12)
        if axis == "n_exec":
            null = [p for p in case["curves"]["null"]["random_points"] if _finite_positive(p["n_exec"])]
            if len(null) >= 2:
                ax.plot([p["n_exec"] for p in null], [p["success"] for p in null], "-", color=KIND_COLORS["random"],
                        lw=1.4, zorder=1, label="null curve (random lengths)")
            ax.set_xlabel("mean N_exec (executed actions per call)", fontsize=8)
            ax.set_title("null model: success vs mean N_exec" + ("" if len(null) >= 2 else " (< 2 random methods)"),
                         fontsize=8)
        else:
            _draw_envelope(ax, case["curves"][axis], KIND_COLORS["fixed"])
            ax.set_xlabel(AXIS_LABELS[axis], fontsize=8)
            ax.set_title(f"frontier on {AXIS_LABELS[axis]}" + (" (headline)" if axis == "calls" else ""), fontsize=8)
        ax.set_ylabel("success (Wilson 95 %)", fontsize=8)
        ax.tick_params(labelsize=7)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="lower left", fontsize=6, frameon=False)
        pending.append((ax, points, texts, colors))
    key_ax.set_axis_off()
    by_method = {r["method"]: r for r in rows}
    lines = ["N=n  fixed-n (blue; hollow: off the", "     envelope on that axis)"]
    for m in others:
        r = by_method.get(m)
        if r is None:
            continue
        gap, ci = r.get("frontier_gap"), r.get("frontier_gap_ci95")
        gap_text = "–" if gap is None else f"{gap:+.2f}" + (f" [{ci[0]:+.2f}, {ci[1]:+.2f}]" if ci else "")
        lines.append(f"{number[m]:>2} {m}: gap {gap_text}")
    size = 6.5 if len(lines) <= 30 else max(3.5, 6.5 * 30 / len(lines))
    key_ax.text(0.0, 1.0, "\n".join(["key (frontier gap on calls, 95 % CI)", *lines]), va="top", ha="left",
                fontsize=size, family="monospace", transform=key_ax.transAxes)
    fig.suptitle(f"{case_title(case, summary)}: success vs cost ({case['n_seeds']} layout seeds)", fontsize=9)
    labels: list[Any] = []
    for ax, points, texts, colors in pending:
        labels += place_labels(ax, points, texts, colors=colors, fontsize=6.5)
    return fig, labels


def frontier_figure_name(case: Mapping[str, Any]) -> str:
    """The PNG name of a case's frontier figure (with ``__s<train seed>`` for training seeds >= 1)."""
    seed = int(case.get("train_seed", 0))
    return f"frontier_{safe_name(case['task'])}__{safe_name(case['condition'])}{f'__s{seed}' if seed else ''}.png"


def write_frontier_figures(run: Run, summary: Mapping[str, Any], figures_dir: Path) -> list[tuple[Path, str]]:
    """One frontier figure per case into ``figures_dir``; returns ``(path, caption)`` pairs."""
    out = []
    for case in summary["frontier"]["cases"]:
        fig, _ = frontier_figure(run, summary, case)
        out.append((save(fig, Path(figures_dir) / frontier_figure_name(case)),
                    f"{case_title(case, summary)}: success (Wilson 95 %) against policy calls per episode "
                    "(headline), NFE per episode, calls per 100 control steps and mean N_exec; blue line = the "
                    "fixed-horizon frontier (upper envelope), green line = the random-length null curve; numbers "
                    "are keyed on the right with each method's frontier gap."))
    return out
