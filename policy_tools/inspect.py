"""Human-readable summaries and plots of TPM and policy files (``policy-tools inspect``)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import npzfile
from .policy import Policy
from .tpm import TPM


def file_kind(path: str | Path) -> str:
    """'tpm' or 'policy', from the file's own metadata."""
    if not Path(path).is_file():
        raise npzfile.ModelFileError(f"{path}: no such file")
    try:
        with npzfile.open_npz(path, "TPM or policy") as z:
            kind = json.loads(str(z["meta"])).get("format")
    except npzfile.ModelFileError:
        raise
    except Exception as exc:
        raise npzfile.ModelFileError(f"{path}: not a TPM or policy file ({type(exc).__name__}: {exc})") from None
    if kind == "lane-change-tpm":
        return "tpm"
    if kind == "lane-change-policy":
        return "policy"
    raise npzfile.ModelFileError(f"{path}: field 'format' is {kind!r}, not a TPM or policy file")


def describe_tpm(t: TPM) -> str:
    n = t.n_own
    lines = [
        f"TPM for the {t.role.upper()} (models the {'LCV' if t.role == 'lkv' else 'LKV'}'s "
        f"{'a_X, a_Y' if t.role == 'lkv' else 'a_X'})",
        "conditioning axes: " + ", ".join(f"{a.name} [{a.lo:g}, {a.hi:g}] x{a.n}" for a in t.cond_axes),
        f"outcomes: a_X [{t.out_ax.lo:g}, {t.out_ax.hi:g}] x{t.out_ax.n}, a_Y [{t.out_ay.lo:g}, {t.out_ay.hi:g}] x{t.out_ay.n}",
        f"samples: {n.sum():.0f} in {int((n > 0).sum())} of {n.size} bins "
        f"(median {np.median(n[n > 0]) if (n > 0).any() else 0:.1f} per occupied bin)",
        f"smoothing: {vars(t.smoothing)}",
    ]
    p = t.provenance
    if p:
        lines.append(f"provenance: {p.get('built_by', '?')}, {p.get('interactions', '?')} interactions, "
                     f"{p.get('samples', '?')} samples, step {p.get('step_s', '?')} s")
        for s in p.get("sources", []):
            lines.append(f"  {s['file']} ({s['format']}) sha256 {s['sha256'][:16]}... "
                         f"lane changes {s.get('lane_changes', 0)}, confirmed {s.get('confirmed', 0)}, "
                         f"interactions {s.get('interactions', 0)}")
    return "\n".join(lines)


def describe_policy(p: Policy) -> str:
    c = p.cfg
    counts = np.bincount(p.table.ravel(), minlength=len(p.action_values))
    top = np.argsort(counts)[::-1][:5]
    lines = [
        f"policy for the {c.role.upper()} ({c.name or 'unnamed'}): {c.n_states:,} states, {len(p.action_values)} actions",
        "grid: " + ", ".join(f"{a.name} [{a.lo:g}, {a.hi:g}] x{a.n}" for a in c.state_axes),
        f"dt {c.dt} s, gamma {c.gamma}, weights {c.weights}, safety_eps {c.safety_eps}",
        f"TPM sha256: {p.meta.get('tpm_sha256', '?')}",
        "most used actions: " + ", ".join(f"{p.action_values[a].tolist()} ({counts[a] / counts.sum():.0%})" for a in top),
    ]
    rep = p.meta.get("solver", {})
    if rep:
        its = rep.get("iterations", [])
        lines.append(f"solver: {rep.get('method')}, converged {rep.get('converged')}, {len(its)} iterations, "
                     f"{rep.get('wall_s')} s; policy changes per iteration {[i['policy_changes'] for i in its]}")
    return "\n".join(lines)


def plot_tpm(t: TPM, png: str | Path, at: tuple[float, float, float]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = t.distribution(*at)
    fig, ax = plt.subplots(figsize=(6, 4))
    if t.role == "lkv":
        im = ax.imshow(p.T, origin="lower", aspect="auto", cmap="viridis",
                       extent=[t.out_ax.lo - t.out_ax.step / 2, t.out_ax.hi + t.out_ax.step / 2,
                               t.out_ay.lo - t.out_ay.step / 2, t.out_ay.hi + t.out_ay.step / 2])
        fig.colorbar(im, ax=ax, label="probability")
        ax.set_xlabel("LCV a_X [m/s²]")
        ax.set_ylabel("LCV a_Y [m/s²]")
    else:
        ax.bar(t.out_ax.values, p[:, 0], width=0.8 * t.out_ax.step)
        ax.set_xlabel("LKV a_X [m/s²]")
        ax.set_ylabel("probability")
    ax.set_title(f"{t.role.upper()} TPM at X_rel={at[0]:g} m, Y_rel={at[1]:g} m, vX_rel={at[2]:g} m/s")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def plot_policy(p: Policy, png: str | Path, y_rel: float, vy_rel: float, v_int: float) -> None:
    """Policy over X_rel x vX_rel at fixed Y_rel, vY_rel and v_intention (one panel per action component)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ax_x, _, ax_v, _, _ = p.cfg.state_axes
    X, V = np.meshgrid(ax_x.values, ax_v.values, indexing="ij")
    S = np.stack([X.ravel(), np.full(X.size, y_rel), V.ravel(), np.full(X.size, vy_rel), np.full(X.size, v_int)], 1)
    acts, _ = p.actions(S)
    k = acts.shape[1]
    fig, axes = plt.subplots(1, k, figsize=(6 * k, 4.2), squeeze=False)
    for c, name in zip(range(k), ("a_X", "a_Y")):
        a = axes[0, c]
        im = a.pcolormesh(X, V, acts[:, c].reshape(X.shape), cmap="coolwarm", shading="nearest",
                          vmin=-np.abs(p.action_values[:, c]).max(), vmax=np.abs(p.action_values[:, c]).max())
        fig.colorbar(im, ax=a, label=f"{p.role.upper()} {name} [m/s²]")
        a.set_xlabel("X_rel = X_LCV - X_LKV [m]")
        a.set_ylabel("vX_rel [m/s]")
        a.set_title(f"{name} at Y_rel={y_rel:g} m, vY_rel={vy_rel:g} m/s, v_int={v_int:g} m/s")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
