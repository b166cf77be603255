"""Matplotlib figures of the evaluation report (headless Agg backend), each saved as a PNG."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt

DPI = 90


def save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def bars(path: Path, labels: Sequence[str], series: dict[str, Sequence[float]], ylabel: str, title: str,
         target: float | None = None, log: bool = False) -> Path:
    """Grouped bars, one group per label (camera, material...), one bar per series; a dashed
    line at `target`."""
    n = max(1, len(series))
    width = 0.8 / n
    fig, ax = plt.subplots(figsize=(max(5.0, 0.38 * len(labels) * n + 2), 3.2))
    x = np.arange(len(labels))
    for i, (name, values) in enumerate(series.items()):
        vals = np.array([np.nan if v is None else v for v in values], float)
        ax.bar(x + (i - (n - 1) / 2) * width, vals, width, label=name)
    if target is not None:
        ax.axhline(target, color="crimson", ls="--", lw=1, label=f"target {target:g}")
    ax.set_xticks(x, labels, rotation=60 if len(labels) > 8 else 0, fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    if log:
        ax.set_yscale("log")
    if n > 1 or target is not None:
        ax.legend(fontsize=8)
    return save(fig, path)


def scatter_by_group(path: Path, groups: Sequence[str], values: Sequence[float], flags: Sequence[bool],
                     ylabel: str, title: str, flag_label: str, other_label: str) -> Path:
    """One dot per item at its group's x position; `flags` picks the colour."""
    order = list(dict.fromkeys(groups))
    xs = np.array([order.index(g) for g in groups], float)
    jitter = (np.arange(len(xs)) % 5 - 2) * 0.06
    vals = np.array(values, float)
    fl = np.array(flags, bool)
    fig, ax = plt.subplots(figsize=(max(5.0, 0.38 * len(order) + 2), 3.2))
    ax.scatter(xs[fl] + jitter[fl], vals[fl], s=12, label=flag_label)
    if (~fl).any():
        ax.scatter(xs[~fl] + jitter[~fl], vals[~fl], s=14, marker="x", color="crimson", label=other_label)
    ax.set_xticks(np.arange(len(order)), order, rotation=60 if len(order) > 8 else 0, fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    return save(fig, path)


def heatmap(path: Path, matrix: np.ndarray, rows: Sequence[str], cols: Sequence[str], label: str, title: str,
            fmt: str = "{:.1f}", cmap: str = "viridis") -> Path:
    """A labelled matrix (rows × cols) with the value written in each cell; NaN cells blank."""
    fig, ax = plt.subplots(figsize=(max(4.0, 0.9 * len(cols) + 2.5), max(2.2, 0.45 * len(rows) + 1.2)))
    m = np.ma.masked_invalid(np.asarray(matrix, float))
    im = ax.imshow(m, cmap=cmap, aspect="auto")
    ax.set_xticks(np.arange(len(cols)), cols, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(np.arange(len(rows)), rows, fontsize=8)
    for (i, j), v in np.ndenumerate(np.asarray(matrix, float)):
        if np.isfinite(v):
            ax.text(j, i, fmt.format(v), ha="center", va="center", fontsize=7, color="w")
    fig.colorbar(im, ax=ax, label=label)
    ax.set_title(title, fontsize=10)
    return save(fig, path)


def lines(path: Path, series: dict[str, tuple[Sequence[float], Sequence[float]]], xlabel: str, ylabel: str,
          title: str, target: float | None = None, markers: bool = True, target_label: str | None = None) -> Path:
    fig, ax = plt.subplots(figsize=(6.0, 3.2))
    for name, (x, y) in series.items():
        ax.plot(x, y, marker="o" if markers else None, ms=3, lw=1.2, label=name)
    if target is not None:
        ax.axhline(target, color="crimson", ls="--", lw=1, label=target_label or f"target {target:.3g}")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return save(fig, path)


def boxes(path: Path, data: dict[str, Sequence[float]], ylabel: str, title: str) -> Path:
    fig, ax = plt.subplots(figsize=(max(4.0, 1.3 * len(data) + 2), 3.2))
    ax.boxplot(list(data.values()), showfliers=True)
    ax.set_xticks(np.arange(1, len(data) + 1), list(data), rotation=20, fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    return save(fig, path)


def image_grid(path: Path, rows: list[list[np.ndarray]], row_labels: Sequence[str], col_labels: Sequence[str],
               title: str, colorbar: tuple[str, float, str] | None = None) -> Path:
    """Images (H, W, 3 in [0, 1], or H, W scalars shown with the colour bar's map and range)."""
    nr, nc = len(rows), max(len(r) for r in rows)
    h, w = rows[0][0].shape[:2]
    cell = 2.6
    fig, axes = plt.subplots(nr, nc, figsize=(cell * nc * w / max(h, w) + 0.6 * bool(colorbar),
                                              cell * nr * h / max(h, w) + 0.5), squeeze=False)
    last = None
    for i, row in enumerate(rows):
        for j in range(nc):
            ax = axes[i][j]
            ax.set_xticks([])
            ax.set_yticks([])
            if j >= len(row) or row[j] is None:
                ax.axis("off")
                continue
            img = row[j]
            if img.ndim == 2:
                _, vmax, cmap = colorbar if colorbar else ("", float(np.nanmax(img)) or 1.0, "magma")
                last = ax.imshow(img, cmap=cmap, vmin=0, vmax=vmax)
            else:
                ax.imshow(np.clip(img, 0, 1))
            if i == 0 and j < len(col_labels):
                ax.set_title(col_labels[j], fontsize=8)
            if j == 0:
                ax.set_ylabel(row_labels[i], fontsize=7)
    fig.suptitle(title, fontsize=10)
    if colorbar and last is not None:
        fig.colorbar(last, ax=axes.ravel().tolist(), shrink=0.8, label=colorbar[0])
        fig.savefig(path, dpi=DPI)
        plt.close(fig)
        return path
    return save(fig, path)


def colourise(values: np.ndarray, vmax: float, cmap: str = "magma") -> np.ndarray:
    """Scalars → RGB in [0, 1] with a matplotlib colour map over [0, vmax]."""
    return matplotlib.colormaps[cmap](np.clip(np.asarray(values, float) / max(vmax, 1e-12), 0, 1))[..., :3]


def stacked_costs(path: Path, names: Sequence[str], wall: Sequence[float], cpu: Sequence[float],
                  mem: Sequence[float]) -> Path:
    fig, (a, b) = plt.subplots(1, 2, figsize=(9.0, 3.2))
    x = np.arange(len(names))
    a.bar(x - 0.2, wall, 0.4, label="wall s")
    a.bar(x + 0.2, cpu, 0.4, label="CPU s")
    a.set_xticks(x, names, rotation=30, fontsize=8)
    a.set_ylabel("seconds")
    a.set_title("stage time", fontsize=10)
    a.legend(fontsize=8)
    b.bar(x, mem, 0.6, color="tab:purple")
    b.set_xticks(x, names, rotation=30, fontsize=8)
    b.set_ylabel("peak RSS (MB)")
    b.set_title("stage peak memory", fontsize=10)
    return save(fig, path)
