"""Held-out validation of TPMs: grouped K-fold cross-validation of the opponent's next action.

Every interaction belongs to the group of its file (files that share traffic, see
:mod:`policy_tools.data.dedup`); whole groups go to folds, so no recorded vehicle state is on both sides
of a split.  Groups are dealt to folds largest first, each to the fold holding the fewest interactions
(ties: the lower fold), a rule fixed before any score is seen.

The score of a model on a held-out sample is the log-likelihood (nats) of the opponent's observed
acceleration, split between its nearest outcome nodes exactly as when counting
(:func:`policy_tools.tpm.outcome_weights`): ``sum_o w_o log p(o | state)``, with ``p`` looked up by
the same multilinear interpolation between bins that the MDP uses.  Probabilities below
:data:`FLOOR` count as :data:`FLOOR` (only the unsmoothed frequencies have zeros); the share of samples
that hit a zero is reported.

Models compared in one run, each fitted on the training folds only:

* ``pooled``: the pooled marginal, no conditioning on the state;
* ``unsmoothed``: the bins' own frequencies (a bin without training data falls back to ``pooled``);
* ``shipped``: the smoothing of the shipped TPMs before this validation existed (4 / 4 pseudo-counts,
  one bin);
* every smoothing of the grid (``kappa`` x ``kappa_nb`` x ``sigma_bins`` x ``uniform_prior``); the best
  mean held-out score is the chosen one;
* ``pooled+prior``: the pooled marginal with the chosen smoothing's ``uniform_prior``, which tells how
  much of the chosen model's gain over ``pooled`` comes from conditioning on the state.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from itertools import product
from typing import Any

import numpy as np

from .grid import Axis
from .tpm import TPM, Samples, Smoothing, count, outcome_weights, smooth

FLOOR = 1e-6
SHIPPED_BEFORE = Smoothing(kappa=4.0, kappa_nb=4.0, sigma_bins=1.0)
KAPPA_GRID = (1.0, 4.0, 16.0, 64.0, 256.0, 1024.0, 4096.0)
KAPPA_NB_GRID = (4.0, 16.0, 64.0, 256.0)
SIGMA_GRID = (1.0, 2.0, 3.0)
UNIFORM_GRID = (0.0, 1.0, 4.0, 16.0, 64.0, 256.0)


def smoothing_grid() -> list[Smoothing]:
    return [Smoothing(kappa=k, kappa_nb=kn, sigma_bins=s, uniform_prior=u)
            for k, kn, s, u in product(KAPPA_GRID, KAPPA_NB_GRID, SIGMA_GRID, UNIFORM_GRID)]


def assign_folds(groups: list[int], k: int) -> np.ndarray:
    """Fold of each interaction: groups dealt largest first to the fold with the fewest interactions."""
    sizes = Counter(groups)
    if k < 2:
        raise ValueError(f"--folds must be at least 2, got {k}")
    if k > len(sizes):
        raise ValueError(f"--folds {k}: the sources hold only {len(sizes)} groups of files that share no traffic")
    load = [0] * k
    fold_of: dict[int, int] = {}
    for g, n in sorted(sizes.items(), key=lambda kv: (-kv[1], kv[0])):
        f = min(range(k), key=lambda i: (load[i], i))
        fold_of[g] = f
        load[f] += n
    return np.array([fold_of[g] for g in groups], int)


@dataclass(frozen=True)
class TpmAxes:
    role: str
    cond: tuple[Axis, Axis, Axis]
    out_ax: Axis
    out_ay: Axis


def _tpm(axes: TpmAxes, counts: np.ndarray, probs: np.ndarray, smoothing: Smoothing) -> TPM:
    return TPM(axes.role, axes.cond, axes.out_ax, axes.out_ay, counts, probs, np.zeros(counts.shape[:3]), smoothing)


def pooled_probs(counts: np.ndarray, uniform_prior: float = 0.0) -> np.ndarray:
    flat = counts.sum(axis=(0, 1, 2))
    flat = flat + uniform_prior / flat.size
    return np.broadcast_to(flat / flat.sum(), counts.shape).copy()


def unsmoothed_probs(counts: np.ndarray) -> np.ndarray:
    n = counts.sum(axis=(3, 4), keepdims=True)
    return np.where(n > 0, counts / np.maximum(n, 1e-300), pooled_probs(counts))


def predicted(tpm: TPM, samples: Samples) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """(p(outcomes | state) per sample, the samples' soft outcomes)."""
    return tpm.distribution(samples.x_rel, samples.y_rel, samples.vx_rel), outcome_weights(
        samples, tpm.role, tpm.out_ax, tpm.out_ay)


def log_likelihood(tpm: TPM, samples: Samples) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample held-out log-likelihood (nats) and whether the sample met a zero probability."""
    p, soft = predicted(tpm, samples)
    rows = np.arange(len(samples))
    ll = np.zeros(len(samples))
    zero = np.zeros(len(samples), bool)
    for ia, ib, w in soft:
        pi = p[rows, ia, ib]
        ll += w * np.log(np.maximum(pi, FLOOR))
        zero |= (w > 0) & (pi < FLOOR)
    return ll, zero


@dataclass
class ModelScore:
    name: str
    ll: np.ndarray  # per held-out sample, in sample order of the folds
    zero: np.ndarray
    fold_means: list[float]
    smoothing: Smoothing | None = None

    @property
    def mean(self) -> float:
        return float(self.ll.mean())

    def to_dict(self) -> dict[str, Any]:
        d = {"model": self.name, "mean_loglik": self.mean, "fold_means": self.fold_means,
             "zero_probability_share": float(self.zero.mean())}
        if self.smoothing is not None:
            d["smoothing"] = vars(self.smoothing)
        return d


@dataclass
class Validation:
    role: str
    folds: int
    n_samples: int
    n_interactions: int
    fold_sizes: list[int]  # interactions per fold
    scores: dict[str, ModelScore]
    chosen: ModelScore
    calibration: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)

    def table(self) -> str:
        rows = ["| model | held-out log-likelihood [nats / sample] | per fold | samples meeting p = 0 |", "|---|---|---|---|"]
        c = self.chosen.smoothing
        labels = {"pooled": "pooled marginal (no state)", "unsmoothed": "unsmoothed bin frequencies",
                  "shipped": "previous smoothing (kappa 4, kappa_nb 4, sigma 1 bin, no uniform prior)",
                  "pooled+prior": f"pooled marginal + the chosen uniform prior ({c.uniform_prior:g})",
                  "chosen": f"chosen smoothing (kappa {c.kappa:g}, kappa_nb {c.kappa_nb:g}, sigma {c.sigma_bins:g} bins, "
                            f"uniform prior {c.uniform_prior:g})"}
        for key, label in labels.items():
            m = self.chosen if key == "chosen" else self.scores[key]
            rows.append(f"| {label} | {m.mean:.3f} | {' '.join(f'{v:.2f}' for v in m.fold_means)} | "
                        f"{100 * m.zero.mean():.1f} % |")
        return "\n".join(rows)

    def to_dict(self) -> dict[str, Any]:
        return {"role": self.role, "folds": self.folds, "fold_interactions": self.fold_sizes,
                "samples": self.n_samples, "interactions": self.n_interactions,
                "chosen": self.chosen.to_dict(),
                "baselines": {k: self.scores[k].to_dict() for k in ("pooled", "unsmoothed", "shipped", "pooled+prior")},
                "floor": FLOOR, "grid": {"kappa": list(KAPPA_GRID), "kappa_nb": list(KAPPA_NB_GRID),
                                         "sigma_bins": list(SIGMA_GRID), "uniform_prior": list(UNIFORM_GRID)}}


def cross_validate(per_interaction: list[Samples], groups: list[int], axes: TpmAxes, k: int,
                   grid: list[Smoothing] | None = None, calibration: bool = False) -> Validation:
    """Grouped K-fold cross-validation of the pooled, unsmoothed, shipped and every grid smoothing."""
    fold = assign_folds(groups, k)
    grid = grid if grid is not None else smoothing_grid()
    models: dict[str, Smoothing | None] = {"pooled": None, "unsmoothed": None, "shipped": SHIPPED_BEFORE}
    models |= {f"pooled+prior:{u:g}": Smoothing(uniform_prior=u) for u in sorted({g.uniform_prior for g in grid})}
    models |= {f"grid:{i}": s for i, s in enumerate(grid)}
    lls: dict[str, list[np.ndarray]] = {m: [] for m in models}
    zeros: dict[str, list[np.ndarray]] = {m: [] for m in models}
    preds: dict[str, list] = {m: [] for m in models}
    for f in range(k):
        train = Samples.concat([s for s, fi in zip(per_interaction, fold) if fi != f])
        test = Samples.concat([s for s, fi in zip(per_interaction, fold) if fi == f])
        if len(train) == 0 or len(test) == 0:
            raise ValueError(f"fold {f} has no {'training' if len(train) == 0 else 'test'} samples")
        counts = count(train, axes.role, axes.cond, axes.out_ax, axes.out_ay)
        for name, sm in models.items():
            if name == "pooled":
                probs = pooled_probs(counts)
            elif name.startswith("pooled+prior"):
                probs = pooled_probs(counts, sm.uniform_prior)
            elif name == "unsmoothed":
                probs = unsmoothed_probs(counts)
            else:
                probs = smooth(counts, sm)[0]
            tpm = _tpm(axes, counts, probs, sm or Smoothing())
            ll, z = log_likelihood(tpm, test)
            lls[name].append(ll)
            zeros[name].append(z)
            if calibration:
                preds[name].append(predicted(tpm, test))
    scores = {name: ModelScore(name, np.concatenate(lls[name]), np.concatenate(zeros[name]),
                               [float(x.mean()) for x in lls[name]], models[name]) for name in models}
    best = max((n for n in models if n.startswith("grid:")), key=lambda n: (scores[n].mean, -int(n[5:])))
    scores["pooled+prior"] = scores[f"pooled+prior:{scores[best].smoothing.uniform_prior:g}"]
    v = Validation(axes.role, k, sum(len(s) for s in per_interaction), len(per_interaction),
                   [int((fold == f).sum()) for f in range(k)], scores, scores[best])
    if calibration:
        for name in ("pooled", "unsmoothed", best):
            v.calibration["chosen" if name == best else name] = reliability(preds[name])
    return v


def reliability(preds: list, edges: np.ndarray = np.array([0, .02, .05, .1, .2, .3, .4, .5, .6, .8, 1.0001])
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predicted vs observed probability: (mean predicted, observed frequency, weight) per bin of the
    predicted probability, pooled over every outcome of every held-out sample."""
    ps, ws = [], []
    for p, soft in preds:
        target = np.zeros_like(p)
        rows = np.arange(p.shape[0])
        for ia, ib, w in soft:
            np.add.at(target, (rows, ia, ib), w)
        ps.append(p.ravel())
        ws.append(target.ravel())
    p, w = np.concatenate(ps), np.concatenate(ws)
    b = np.digitize(p, edges) - 1
    mp, obs, n = [], [], []
    for i in range(len(edges) - 1):
        sel = b == i
        if sel.any():
            mp.append(p[sel].mean())
            obs.append(w[sel].mean())
            n.append(int(sel.sum()))
    return np.array(mp), np.array(obs), np.array(n)


def plot_calibration(v: Validation, png) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 5))
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="perfect calibration")
    style = {"pooled": ("tab:gray", "s"), "unsmoothed": ("tab:orange", "^"), "chosen": ("tab:blue", "o")}
    for name, (mp, obs, n) in v.calibration.items():
        c, m = style[name]
        ax.plot(mp, obs, color=c, marker=m, label=f"{name} ({v.scores[name].mean if name != 'chosen' else v.chosen.mean:.3f} nats)")
    ax.set_xlabel("predicted probability of an outcome")
    ax.set_ylabel("observed frequency (held-out folds)")
    ax.set_title(f"{v.role.upper()} TPM, {v.folds}-fold grouped cross-validation\n"
                 f"{v.n_interactions} interactions, {v.n_samples} samples")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def fold_tpms(per_interaction: list[Samples], fold: np.ndarray, shipped: TPM) -> dict[int, TPM]:
    """For each fold, the TPM of the other folds' samples, with the shipped TPM's axes and smoothing."""
    from .tpm import build

    out = {}
    for f in sorted(set(int(x) for x in fold)):
        train = Samples.concat([s for s, fi in zip(per_interaction, fold) if fi != f])
        out[f] = build(train, shipped.role, shipped.cond_axes, shipped.out_ax, shipped.out_ay, shipped.smoothing,
                       {"fold": f, "note": "training folds of a grouped cross-validation"})
    return out
