"""Figures: the paper's Fig. 6 layout (V_N over time; its first difference against the stage
cost) for one or several checkpoints side by side, and Fig. 4 (PCA of each layer's predicted
proprio trajectory against the ground truth)."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def plot_stability(reports: list[dict], path: str | Path) -> Path:
    """Top: V_N(n) with the perturbations marked; bottom: Delta V_N(n) and -alpha * l(n)."""
    fig, axes = plt.subplots(2, len(reports), figsize=(5 * len(reports), 6), squeeze=False, sharex="col")
    for col, rep in enumerate(reports):
        steps = np.array([s["step"] for s in rep["steps"]])
        v = np.array([s["V_N"] for s in rep["steps"]])
        v_nom = np.array([np.nan if s["V_N_nominal"] is None else s["V_N_nominal"] for s in rep["steps"]])
        band = rep["summary"]["bounded_region_band"]
        l0 = np.array([s["l"] for s in rep["steps"]])
        dv = np.array([np.nan if s["dV"] is None else s["dV"] for s in rep["steps"]])
        top, bottom = axes[0, col], axes[1, col]
        top.plot(steps, v_nom, color="grey", lw=1, ls=":",
                 label=f"$V_N$ unperturbed (success={rep['summary']['nominal_success']})")
        top.plot(steps, v, color="tab:blue", lw=1.5, label="$V_N$ perturbed")
        bottom.plot(steps, dv, color="tab:green", lw=1.2, label=r"$\Delta V_N(n) = V_N(n+1) - V_N(n)$")
        bottom.plot(steps, -rep["alpha"] * l0, color="tab:red", lw=1.2, label=rf"$-\alpha\,\ell(n)$, $\alpha$={rep['alpha']}")
        bottom.axhline(0, color="black", lw=0.5)
        labelled = False
        for p, summary in zip(rep["perturbations"], rep["summary"]["perturbations"], strict=True):
            i = summary["at"]
            if i is None:  # the episode ended before this perturbation
                continue
            top.hlines((1 + band) * summary["v_before"], steps[i], steps[min(len(steps) - 1, i + 60)],
                       color="grey", lw=1, label=None if labelled else "bounded region")
            labelled = True
            for ax in (top, bottom):
                ax.axvline(p["step"], color="tab:orange", ls="--", lw=1)
            top.annotate(p["kind"], (p["step"], top.get_ylim()[1]), fontsize=8, color="tab:orange",
                         ha="left", va="top")
        name = Path(rep["checkpoint"]).parent.parent.name if "checkpoints" in rep["checkpoint"] else rep["checkpoint"]
        top.set_title(f"{rep['task']} - {name}\nsuccess={rep['summary']['success']}, "
                      f"eq.10 on {100 * (rep['summary']['fraction_eq10'] or 0):.0f}% of re-plans", fontsize=9)
        top.set_ylabel("Lyapunov function $V_N$")
        bottom.set_ylabel("first difference / stage cost")
        bottom.set_xlabel("environment step n")
        top.legend(fontsize=7)
        bottom.legend(fontsize=7)
    return _save(fig, path)


def _save(fig, path: str | Path) -> Path:
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_layer_pca(layers: np.ndarray, truth: np.ndarray, path: str | Path) -> Path:
    """layers: (L, T, S) each layer's predicted proprio trajectory; truth: (T, S).

    One PCA (fit on the ground truth and every layer together) projects all trajectories to 2D;
    points are coloured by time step (blue -> yellow), one panel per layer plus the ground truth.
    """
    n_layers, t, _ = layers.shape
    stacked = np.concatenate([layers.reshape(-1, layers.shape[-1]), truth])
    mean = stacked.mean(0)
    _, s, vt = np.linalg.svd(stacked - mean, full_matrices=False)
    ratio = s**2 / (s**2).sum()
    project = lambda x: (x - mean) @ vt[:2].T  # noqa: E731
    fig, axes = plt.subplots(1, n_layers + 1, figsize=(2.6 * (n_layers + 1), 2.8), sharex=True, sharey=True)
    colours = np.linspace(0, 1, t)
    for i in range(n_layers + 1):
        xy = project(layers[i] if i < n_layers else truth)
        axes[i].scatter(xy[:, 0], xy[:, 1], c=colours, cmap="viridis", s=10)
        axes[i].set_title(f"Trajectory {i + 1}" if i < n_layers else "Trajectory gt", fontsize=9)
        axes[i].set_xlabel(f"PC1 ({100 * ratio[0]:.1f}%)", fontsize=8)
    axes[0].set_ylabel(f"PC2 ({100 * ratio[1]:.1f}%)", fontsize=8)
    return _save(fig, path)


def plot_suite(rows: list[dict], path: str | Path, title: str) -> Path:
    """Fig. 6 over seeds: V_N against steps since the perturbation, median and interquartile band,
    per perturbation kind (columns) and policy / mu (colours), unperturbed runs dotted."""
    kinds = sorted({r["kind"] for r in rows})
    fig, axes = plt.subplots(1, len(kinds), figsize=(5 * len(kinds), 3.6), squeeze=False)
    colours = iter(plt.rcParams["axes.prop_cycle"].by_key()["color"] * 4)
    for (policy, mu) in sorted({(r["policy"], r["mu"]) for r in rows}):
        colour = next(colours)
        for ax, kind in zip(axes[0], kinds, strict=True):
            group = [r for r in rows if r["kind"] == kind and r["policy"] == policy and r["mu"] == mu]
            if not group:
                continue
            grid = np.array(sorted({d for r in group for d in r["trace"]["dt"]}))
            for key, style in (("v", "-"), ("v_nominal", ":")):
                curves = np.array([np.interp(grid, r["trace"]["dt"], [np.nan if x is None else x for x in r["trace"][key]],
                                             left=np.nan, right=np.nan) for r in group])
                with np.errstate(all="ignore"):
                    lo, med, hi = np.nanpercentile(curves, [25, 50, 75], axis=0)
                label = f"{policy}, mu={mu}" + (" (unperturbed)" if key == "v_nominal" else f", {len(group)} seeds")
                ax.plot(grid, med, style, color=colour, lw=1.4, label=label)
                if key == "v":
                    ax.fill_between(grid, lo, hi, color=colour, alpha=0.2, lw=0)
    for ax, kind in zip(axes[0], kinds, strict=True):
        ax.axvline(0, color="tab:orange", ls="--", lw=1)
        ax.set_title(f"{title}: {kind}")
        ax.set_xlabel("steps since the perturbation")
        ax.set_ylabel("$V_N$ (median, IQR band)")
        ax.grid(alpha=0.3)
    axes[0, -1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
