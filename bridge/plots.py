"""PNG plots of a scenario run, in the spirit of the paper's figures (headless: Agg backend).

- dVRK (Fig. 3): both tools' trajectories over the board (left blue, right dotted red) and the
  left master's force over time; plus the shaft-shaft distance against d_safe.
- infant (Fig. 6, Fig. 7): each shaft's distance to its entry-sphere centre against the radius;
  each tool tip's distance to its six cuboid walls.
All distances are computed from the simulated encoder readings.
"""
from __future__ import annotations

import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _t(res):
    return res.metrics["t"] - res.bridge.recorder.t[0]


def _rows(qp, prefix: str):
    return [i for i, n in enumerate(qp.names) if n.startswith(prefix)]


MIN_CYCLES = 2   # fewer recorded cycles than this: no plots (nothing to draw a line through)


def plot_run(res, out_dir: str | pathlib.Path) -> list[pathlib.Path]:
    """The run's figures as PNGs in ``out_dir``; none (an empty list) for a run shorter than
    ``MIN_CYCLES`` recorded cycles (a run stopped at once, a ``--duration`` below one period)."""
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if res.bridge.recorder is None or res.bridge.recorder.n < MIN_CYCLES:
        return []
    if res.scenario.name == "dvrk-priority":
        return [_dvrk_fig3(res, out / "fig3_trajectories_force.png"), _dvrk_shafts(res, out / "shaft_distance.png")]
    if res.scenario.name == "infant-peg-transfer":
        return [_infant_fig6(res, out / "fig6_entry_sphere.png"), _infant_fig7(res, out / "fig7_cuboid_walls.png")]
    return [_fixtures(res, out / "fixtures.png")]


def _fixtures(res, path):
    """Any workcell: each fixture's distance (reported rows) against its limit, and the tool paths."""
    b, m = res.bridge, res.metrics
    t = _t(res)
    fig, (ax, axp) = plt.subplots(1, 2, figsize=(12, 4.5))
    row = 0
    for c in b.qp.constraints:
        for r in range(c.rows):
            if c.reported_rows is None or r in c.reported_rows:
                line, = ax.plot(t, m["dist"][:, row] * 1e3, lw=0.9, label=c.names[r])
                ax.axhline(c.d_safe * 1e3, color=line.get_color(), ls="--", lw=0.7)
            row += 1
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance (mm); dashed: d_safe or radius")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("virtual fixtures, from the encoders")
    tips = m["tips"] * 1e3
    for i, k in enumerate(b.kins):
        axp.plot(tips[:, i, 0], tips[:, i, 1], lw=1.0, label=k.name)
    axp.set_xlabel("x (mm)")
    axp.set_ylabel("y (mm)")
    axp.set_aspect("equal", adjustable="datalim")
    axp.grid(alpha=0.3)
    axp.legend(fontsize=7)
    axp.set_title("tool tips seen from above")
    return _save(fig, path)


def _dvrk_fig3(res, path):
    m, rec, b = res.metrics, res.bridge.recorder, res.bridge
    tips = m["tips"] * 1e3
    t = _t(res)
    fig, (ax, axf) = plt.subplots(1, 2, figsize=(12, 5))
    ax.plot(tips[:, 0, 0], tips[:, 0, 1], "b-", lw=1.2, label="left tool")
    ax.plot(tips[:, 1, 0], tips[:, 1, 1], "r:", lw=2.0, label="right tool")
    pegs = np.array(res.scenario.meta["pegs"]) * 1e3
    ax.plot(pegs[:, 0], pegs[:, 1], "ko", mfc="none", ms=9, label="left tool's pegs")
    for i, p in enumerate(pegs):
        ax.annotate(str(i + 1), p[:2], textcoords="offset points", xytext=(6, 6))
    c = np.array(b.scene.meta["central_peg"]) * 1e3
    ax.plot(c[0], c[1], "ks", mfc="none", ms=9, label="central peg (right tool)")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"tool trajectories over the board, beta = {res.summary['beta']}")
    n = rec.n
    tt = rec.t[:n] - rec.t[0]
    for p, pr in enumerate(b.pairs):
        f = np.linalg.norm(rec.force[:n, p], axis=1)
        axf.plot(tt, f, "b-" if pr.name == "left" else "r:", lw=1.2, label=f"{pr.master.name} ({pr.name})")
    axf.set_xlabel("time (s)")
    axf.set_ylabel("master force (N)")
    axf.grid(alpha=0.3)
    axf.legend()
    axf.set_title("force feedback (Eq. 7)")
    return _save(fig, path)


def _dvrk_shafts(res, path):
    b = res.bridge
    i = _rows(b.qp, "shaft_shaft")[0]
    d = res.metrics["dist"][:, i] * 1e3
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(_t(res), d, "k-", lw=1.0, label="shaft-shaft distance (encoders)")
    ax.axhline(b.qp.d_safe[i] * 1e3, color="r", ls="--", label="d_safe")
    finite = d[np.isfinite(d)]
    ax.set_ylim(0, max(40.0, float(finite.min()) + 10 if finite.size else 0.0))
    ax.set_xlabel("time (s)")
    ax.set_ylabel("mm")
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, path)


def _infant_fig6(res, path):
    b = res.bridge
    t = _t(res)
    fig, ax = plt.subplots(figsize=(9, 4))
    for name, style in (("left", "b-"), ("right", "r-")):
        i = _rows(b.qp, f"{name}/entry_sphere")[0]
        ax.plot(t, res.metrics["dist"][:, i] * 1e3, style, lw=0.9, label=f"{name} shaft")
    r = res.scenario.meta["entry_radius"] * 1e3
    ax.axhline(r, color="k", ls="--", label=f"entry-sphere radius {r:.1f} mm")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("shaft distance to entry-sphere centre (mm)")
    ax.set_ylim(0, r * 1.4)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    ax.set_title("entry spheres (paper Fig. 6), from the encoders")
    return _save(fig, path)


def _infant_fig7(res, path):
    b = res.bridge
    t = _t(res)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), sharey=True)
    for ax, name in zip(axes, ("left", "right")):
        for i in _rows(b.qp, f"{name}/cuboid"):
            ax.plot(t, res.metrics["dist"][:, i] * 1e3, lw=0.9, label=b.qp.names[i].split("/")[-1] + " wall")
        ax.axhline(0.0, color="k", ls="--")
        ax.set_title(f"{name} tool tip to its cuboid walls (paper Fig. 7)")
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=3)
    axes[0].set_ylabel("distance (mm), < 0 = outside")
    return _save(fig, path)
