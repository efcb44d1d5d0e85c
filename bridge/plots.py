"""PNG plots of a scenario run, in the spirit of the paper's figures (headless: Agg backend).

- dVRK (Fig. 3): both tools' trajectories over the board (left blue, right dotted red) and the
  left master's force over time; plus the shaft-shaft distance against d_safe.
- infant (Fig. 6, Fig. 7): each shaft's distance to its entry-sphere centre against the radius;
  each tool tip's distance to its six cuboid walls.
All distances are computed from the encoder readings (simulated or real).

One data path: ``plot(PlotData, out_dir)``. ``PlotData.of_run`` takes a run's in-memory recorder
(``run --plots``), ``bridge.recording.read`` fills the same ``Recorder`` structure from an MCAP
recording and ``PlotData.of_recording`` turns it into the same ``PlotData`` (``teleop-bridge plot``).
"""
from __future__ import annotations

import pathlib
from dataclasses import dataclass, field

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


@dataclass
class PairInfo:
    name: str
    master: str


@dataclass
class PlotData:
    """What the figures read: the workcell's name and controller (``kins``, ``qp``: rows, names,
    d_safe), the pairs, the scenario's figure hints (``meta``: pegs, central_peg, entry_radius),
    the recorded cycles (``rec``, a ``recorder.Recorder``) and the encoder metrics of
    ``Recorder.encoder_metrics`` (tips and distances from the measured joints)."""

    name: str
    beta: float | None
    kins: list
    qp: object
    pairs: list[PairInfo]
    rec: object
    metrics: dict
    meta: dict = field(default_factory=dict)

    @classmethod
    def of_run(cls, res) -> "PlotData":
        """A finished ``scenario_run.RunResult`` (its in-memory recorder)."""
        b = res.bridge
        meta = {**b.scene.meta, **res.scenario.meta}
        return cls(res.scenario.name, res.summary.get("beta"), b.kins, b.qp,
                   [PairInfo(pr.name, pr.master.name) for pr in b.pairs], b.recorder, res.metrics, meta)

    @classmethod
    def of_recording(cls, recording) -> "PlotData":
        """A ``bridge.recording.Recording`` read from MCAP files (its scene rebuilt from the
        workcell it carries; the encoder metrics computed here, as after a run)."""
        from types import SimpleNamespace

        scene, qp = recording.scene, recording.qp
        metrics = recording.recorder.encoder_metrics(SimpleNamespace(kins=scene.kins, qp=qp))
        return cls(recording.name, recording.meta.get("beta"), scene.kins, qp,
                   [PairInfo(p, m) for p, m in recording.pairs], recording.recorder, metrics,
                   dict(recording.meta))


def _t(d: PlotData):
    return d.metrics["t"] - d.rec.t[0]


def _rows(qp, prefix: str):
    return [i for i, n in enumerate(qp.names) if n.startswith(prefix)]


MIN_CYCLES = 2   # fewer recorded cycles than this: no plots (nothing to draw a line through)


def plot_run(res, out_dir: str | pathlib.Path) -> list[pathlib.Path]:
    """``plot`` of a finished run (``run --plots``)."""
    if res.bridge.recorder is None:
        pathlib.Path(out_dir).mkdir(parents=True, exist_ok=True)
        return []
    return plot(PlotData.of_run(res), out_dir)


def plot(res: PlotData, out_dir: str | pathlib.Path) -> list[pathlib.Path]:
    """The figures as PNGs in ``out_dir``; none (an empty list) for fewer than ``MIN_CYCLES``
    recorded cycles (a run stopped at once, a ``--duration`` below one period)."""
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if res.rec is None or res.rec.n < MIN_CYCLES:
        return []
    if res.name == "dvrk-priority":
        return [_dvrk_fig3(res, out / "fig3_trajectories_force.png"), _dvrk_shafts(res, out / "shaft_distance.png")]
    if res.name == "infant-peg-transfer":
        return [_infant_fig6(res, out / "fig6_entry_sphere.png"), _infant_fig7(res, out / "fig7_cuboid_walls.png")]
    return [_fixtures(res, out / "fixtures.png")]


def _fixtures(res, path):
    """Any workcell: each fixture's distance (reported rows) against its limit, and the tool paths."""
    m = res.metrics
    t = _t(res)
    fig, (ax, axp) = plt.subplots(1, 2, figsize=(12, 4.5))
    row = 0
    for c in res.qp.constraints:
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
    for i, k in enumerate(res.kins):
        axp.plot(tips[:, i, 0], tips[:, i, 1], lw=1.0, label=k.name)
    axp.set_xlabel("x (mm)")
    axp.set_ylabel("y (mm)")
    axp.set_aspect("equal", adjustable="datalim")
    axp.grid(alpha=0.3)
    axp.legend(fontsize=7)
    axp.set_title("tool tips seen from above")
    return _save(fig, path)


def _dvrk_fig3(res, path):
    m, rec = res.metrics, res.rec
    tips = m["tips"] * 1e3
    t = _t(res)
    fig, (ax, axf) = plt.subplots(1, 2, figsize=(12, 5))
    ax.plot(tips[:, 0, 0], tips[:, 0, 1], "b-", lw=1.2, label="left tool")
    ax.plot(tips[:, 1, 0], tips[:, 1, 1], "r:", lw=2.0, label="right tool")
    pegs = np.array(res.meta["pegs"]) * 1e3
    ax.plot(pegs[:, 0], pegs[:, 1], "ko", mfc="none", ms=9, label="left tool's pegs")
    for i, p in enumerate(pegs):
        ax.annotate(str(i + 1), p[:2], textcoords="offset points", xytext=(6, 6))
    c = np.array(res.meta["central_peg"]) * 1e3
    ax.plot(c[0], c[1], "ks", mfc="none", ms=9, label="central peg (right tool)")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"tool trajectories over the board, beta = {res.beta}")
    n = rec.n
    tt = rec.t[:n] - rec.t[0]
    for p, pr in enumerate(res.pairs):
        f = np.linalg.norm(rec.force[:n, p], axis=1)
        axf.plot(tt, f, "b-" if pr.name == "left" else "r:", lw=1.2, label=f"{pr.master} ({pr.name})")
    axf.set_xlabel("time (s)")
    axf.set_ylabel("master force (N)")
    axf.grid(alpha=0.3)
    axf.legend()
    axf.set_title("force feedback (Eq. 7)")
    return _save(fig, path)


def _dvrk_shafts(res, path):
    qp = res.qp
    i = _rows(qp, "shaft_shaft")[0]
    d = res.metrics["dist"][:, i] * 1e3
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(_t(res), d, "k-", lw=1.0, label="shaft-shaft distance (encoders)")
    ax.axhline(qp.d_safe[i] * 1e3, color="r", ls="--", label="d_safe")
    finite = d[np.isfinite(d)]
    ax.set_ylim(0, max(40.0, float(finite.min()) + 10 if finite.size else 0.0))
    ax.set_xlabel("time (s)")
    ax.set_ylabel("mm")
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, path)


def _infant_fig6(res, path):
    qp = res.qp
    t = _t(res)
    fig, ax = plt.subplots(figsize=(9, 4))
    for name, style in (("left", "b-"), ("right", "r-")):
        i = _rows(qp, f"{name}/entry_sphere")[0]
        ax.plot(t, res.metrics["dist"][:, i] * 1e3, style, lw=0.9, label=f"{name} shaft")
    r = res.meta["entry_radius"] * 1e3
    ax.axhline(r, color="k", ls="--", label=f"entry-sphere radius {r:.1f} mm")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("shaft distance to entry-sphere centre (mm)")
    ax.set_ylim(0, r * 1.4)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    ax.set_title("entry spheres (paper Fig. 6), from the encoders")
    return _save(fig, path)


def _infant_fig7(res, path):
    qp = res.qp
    t = _t(res)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), sharey=True)
    for ax, name in zip(axes, ("left", "right")):
        for i in _rows(qp, f"{name}/cuboid"):
            ax.plot(t, res.metrics["dist"][:, i] * 1e3, lw=0.9, label=qp.names[i].split("/")[-1] + " wall")
        ax.axhline(0.0, color="k", ls="--")
        ax.set_title(f"{name} tool tip to its cuboid walls (paper Fig. 7)")
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=3)
    axes[0].set_ylabel("distance (mm), < 0 = outside")
    return _save(fig, path)
