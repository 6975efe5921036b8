"""Transition probability models of the opponent's accelerations (eq. 1).

* role ``lkv``: the LKV's model of the LCV, p(a_X^LCV, a_Y^LCV | X_rel, Y_rel, vX_rel);
* role ``lcv``: the LCV's model of the LKV, p(a_X^LKV | X_rel, Y_rel, vX_rel).

Conditioning bins are the cells around the nodes of three evenly spaced axes (a sample counts in the
bin of its nearest node).  An observed acceleration is split between its two nearest outcome nodes
(linear weights, so each sample's mean is kept).

Real data is sparse, so each bin borrows strength from its neighbourhood (hierarchical Dirichlet
smoothing; ``kappa``/``kappa_nb`` are pseudo-counts)::

    q_global = n_global / N_global                         (all samples pooled)
    q_nb[b]  = (n_nb[b] + kappa_nb * q_global) / (N_nb[b] + kappa_nb)
    p[b]     = (n[b]    + kappa    * q_nb[b])  / (N[b]    + kappa)

where ``n_nb`` is the count array blurred by a Gaussian of ``sigma_bins`` bins over the three conditioning
axes.  ``N[b]`` (own samples) and ``N_nb[b]`` (neighbourhood samples) are kept as the effective sample
counts.  Outcomes never observed in the whole data set keep probability 0 unless ``uniform_prior`` > 0.
Between bin centres the model is interpolated multilinearly (a convex combination, so sums stay 1).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import npzfile
from .checks import require_memory
from .grid import Axis, linear_weights, nearest_index

FORMAT = "lane-change-tpm"
VERSION = 1

DEFAULT_COND_AXES = (Axis("x_rel", -30.0, 50.0, 17), Axis("y_rel", -0.5, 4.5, 6), Axis("vx_rel", -5.0, 5.0, 11))
DEFAULT_OUT_AX = Axis("ax", -4.0, 4.0, 9)
DEFAULT_OUT_AY = Axis("ay", -1.5, 1.5, 5)


@dataclass(frozen=True)
class Smoothing:
    kappa: float = 4.0
    kappa_nb: float = 4.0
    sigma_bins: float = 1.0
    uniform_prior: float = 0.0

    def __post_init__(self) -> None:
        from .values import Range, number

        for name, hi in (("kappa", 1e12), ("kappa_nb", 1e12), ("sigma_bins", 100.0), ("uniform_prior", 1e12)):
            number(getattr(self, name), f"smoothing field '{name}'", Range(0.0, hi))


@dataclass(frozen=True)
class Samples:
    """TPM training samples: relative state and the opponent's acceleration over the next step."""

    x_rel: np.ndarray
    y_rel: np.ndarray
    vx_rel: np.ndarray
    opp_ax: np.ndarray
    opp_ay: np.ndarray

    def __len__(self) -> int:
        return len(self.x_rel)

    @staticmethod
    def concat(parts: list["Samples"]) -> "Samples":
        if not parts:
            e = np.zeros(0)
            return Samples(e, e, e, e, e)
        return Samples(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("x_rel", "y_rel", "vx_rel", "opp_ax", "opp_ay")))


@dataclass
class TPM:
    role: str
    cond_axes: tuple[Axis, Axis, Axis]
    out_ax: Axis
    out_ay: Axis
    counts: np.ndarray  # (nx, ny, nv, n_ax, n_ay) soft sample counts
    probs: np.ndarray  # same shape, each [i, j, k] sums to 1
    n_nb: np.ndarray  # (nx, ny, nv) neighbourhood sample counts
    smoothing: Smoothing
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def n_own(self) -> np.ndarray:
        return self.counts.sum(axis=(3, 4))

    @property
    def n_outcomes(self) -> int:
        return self.out_ax.n * self.out_ay.n

    def outcome_values(self) -> np.ndarray:
        """(n_outcomes, 2) opponent (a_X, a_Y) of each outcome; a_X varies slowest."""
        g = np.meshgrid(self.out_ax.values, self.out_ay.values, indexing="ij")
        return np.stack(g, axis=-1).reshape(-1, 2)

    def distribution(self, x_rel, y_rel, vx_rel) -> np.ndarray:
        """p(w | state) for arrays of states: shape (..., n_ax, n_ay), interpolated between bins."""
        q = np.broadcast_arrays(*(np.asarray(v, float) for v in (x_rel, y_rel, vx_rel)))
        out = np.zeros(q[0].shape + self.probs.shape[3:])
        w = [linear_weights(a, v)[:2] for a, v in zip(self.cond_axes, q)]
        for cx in (0, 1):
            for cy in (0, 1):
                for cv in (0, 1):
                    idx, wt = [], np.ones(q[0].shape)
                    for c, (i0, w1), a in zip((cx, cy, cv), w, self.cond_axes):
                        idx.append(np.minimum(i0 + c, a.n - 1))
                        wt = wt * (w1 if c else 1.0 - w1)
                    out += wt[..., None, None] * self.probs[idx[0], idx[1], idx[2]]
        return out

    def on_grid(self, x_nodes: np.ndarray, y_nodes: np.ndarray, vx_nodes: np.ndarray) -> np.ndarray:
        """p(w | X_i, Y_j, vX_k) on a tensor grid: shape (nx, ny, nv, n_outcomes)."""
        g = np.meshgrid(x_nodes, y_nodes, vx_nodes, indexing="ij")
        p = self.distribution(*g)
        return p.reshape(p.shape[:3] + (-1,))

    def save(self, path: str | Path) -> None:
        meta = {
            "role": self.role,
            "cond_axes": {a.name: a.to_list() for a in self.cond_axes},
            "out_axes": {"ax": self.out_ax.to_list(), "ay": self.out_ay.to_list()},
            "smoothing": vars(self.smoothing),
            "provenance": self.provenance,
        }
        npzfile.save(path, FORMAT, VERSION, meta, {"counts": self.counts, "probs": self.probs, "n_nb": self.n_nb})

    @classmethod
    def load(cls, path: str | Path) -> "TPM":
        meta, arr = npzfile.load(path, FORMAT, VERSION, {"counts": "f", "probs": "f", "n_nb": "f"})
        try:
            role = meta["role"]
            cond = tuple(Axis.from_spec(n, meta["cond_axes"][n]) for n in ("x_rel", "y_rel", "vx_rel"))
            out_ax = Axis.from_spec("ax", meta["out_axes"]["ax"])
            out_ay = Axis.from_spec("ay", meta["out_axes"]["ay"])
            smoothing = Smoothing(**meta["smoothing"])
        except (KeyError, TypeError, ValueError) as exc:
            raise npzfile.ModelFileError(f"{path}: malformed TPM metadata ({type(exc).__name__}: {exc})") from None
        if role not in ("lkv", "lcv"):
            raise npzfile.ModelFileError(f"{path}: field 'role' must be 'lkv' or 'lcv', got {role!r}")
        shape = tuple(a.n for a in cond) + (out_ax.n, out_ay.n)
        for name in ("counts", "probs"):
            npzfile.require_shape(path, name, arr[name], shape)
        npzfile.require_shape(path, "n_nb", arr["n_nb"], shape[:3])
        sums = arr["probs"].sum(axis=(3, 4))
        if not np.all(np.isfinite(arr["probs"])) or np.any(arr["probs"] < 0) or not np.allclose(sums, 1.0, atol=1e-9):
            raise npzfile.ModelFileError(f"{path}: array 'probs' is not a set of probability distributions")
        return cls(role, cond, out_ax, out_ay, arr["counts"], arr["probs"], arr["n_nb"], smoothing,
                   meta.get("provenance", {}))


def build(
    samples: Samples,
    role: str,
    cond_axes: tuple[Axis, Axis, Axis] = DEFAULT_COND_AXES,
    out_ax: Axis = DEFAULT_OUT_AX,
    out_ay: Axis | None = None,
    smoothing: Smoothing = Smoothing(),
    provenance: dict[str, Any] | None = None,
) -> TPM:
    """Count ``samples`` into bins and smooth them into a TPM (see the module docstring)."""
    if role not in ("lkv", "lcv"):
        raise ValueError(f"role must be 'lkv' or 'lcv', got {role!r}")
    if out_ay is None:
        out_ay = DEFAULT_OUT_AY if role == "lkv" else Axis("ay", 0.0, 0.0, 1)
    if role == "lcv" and out_ay.n != 1:
        raise ValueError("the LCV's TPM models the LKV's a_X only: out_ay must be a single node")
    if len(samples) == 0:
        raise ValueError("no TPM samples: the sources gave no lane-change interaction")
    counts = count(samples, role, cond_axes, out_ax, out_ay)
    probs, n_nb = smooth(counts, smoothing)
    return TPM(role, tuple(cond_axes), out_ax, out_ay, counts, probs, n_nb, smoothing, provenance or {})


def outcome_weights(samples: Samples, role: str, out_ax: Axis, out_ay: Axis) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Each sample's observed acceleration split between its nearest outcome nodes (linear weights, so the
    sample's mean is kept): a list of ``(a_X index, a_Y index, weight)`` arrays whose weights sum to 1."""
    ia0, wa1, _ = linear_weights(out_ax, samples.opp_ax)
    ib0, wb1, _ = linear_weights(out_ay, samples.opp_ay if role == "lkv" else np.zeros(len(samples)))
    out = []
    for ca in (0, 1):
        for cb in (0, 1):
            wt = (wa1 if ca else 1 - wa1) * (wb1 if cb else 1 - wb1)
            out.append((np.minimum(ia0 + ca, out_ax.n - 1), np.minimum(ib0 + cb, out_ay.n - 1), wt))
    return out


#: float64 arrays of a TPM's full shape that a build holds at once (counts, the smoothing's blur, q_nb, p
#: and their temporaries)
BUILD_ARRAYS = 8


def check_size(cond_axes: tuple[Axis, Axis, Axis], out_ax: Axis, out_ay: Axis) -> None:
    """Refuse a TPM whose build would exceed the memory budget (:mod:`policy_tools.checks`)."""
    shape = tuple(a.n for a in cond_axes) + (out_ax.n, out_ay.n)
    bins = " x ".join(f"{a.name} {a.n}" for a in cond_axes)
    require_memory(8 * BUILD_ARRAYS * math.prod(shape),
                   f"a TPM of {bins} bins and {out_ax.n} x {out_ay.n} outcomes")


def count(samples: Samples, role: str, cond_axes: tuple[Axis, Axis, Axis], out_ax: Axis, out_ay: Axis) -> np.ndarray:
    """Soft sample counts per (conditioning bin, outcome): shape (nx, ny, nv, n_ax, n_ay)."""
    check_size(cond_axes, out_ax, out_ay)
    bins = [nearest_index(a, v) for a, v in zip(cond_axes, (samples.x_rel, samples.y_rel, samples.vx_rel))]
    counts = np.zeros(tuple(a.n for a in cond_axes) + (out_ax.n, out_ay.n))
    for ia, ib, wt in outcome_weights(samples, role, out_ax, out_ay):
        np.add.at(counts, (bins[0], bins[1], bins[2], ia, ib), wt)
    return counts


def smooth(counts: np.ndarray, s: Smoothing) -> tuple[np.ndarray, np.ndarray]:
    """Hierarchical Dirichlet smoothing of per-bin outcome counts; returns (probs, neighbourhood counts)."""
    n_out = counts.shape[3] * counts.shape[4]
    flat = counts.reshape(counts.shape[:3] + (n_out,))
    n_g = flat.sum(axis=(0, 1, 2))
    q_g = (n_g + s.uniform_prior / n_out) / (n_g.sum() + s.uniform_prior)
    sigma = (s.sigma_bins,) * 3 + (0,)
    from scipy.ndimage import gaussian_filter  # here: scipy.ndimage costs 0.3 s to import

    n_nb_w = gaussian_filter(flat, sigma=sigma, mode="constant", truncate=3.0) if s.sigma_bins > 0 else flat.copy()
    N_nb = n_nb_w.sum(axis=-1, keepdims=True)
    q_nb = (n_nb_w + s.kappa_nb * q_g) / np.maximum(N_nb + s.kappa_nb, 1e-300)
    q_nb = np.where(N_nb + s.kappa_nb > 0, q_nb, q_g)
    N = flat.sum(axis=-1, keepdims=True)
    p = (flat + s.kappa * q_nb) / np.maximum(N + s.kappa, 1e-300)
    p = np.where(N + s.kappa > 0, p, q_nb)
    p /= p.sum(axis=-1, keepdims=True)
    if not (np.isfinite(p).all() and np.allclose(p.sum(axis=-1), 1.0)):  # an invariant, not a user error
        raise ValueError(f"smoothing {vars(s)} gave probabilities that are not finite or do not sum to 1")
    return p.reshape(counts.shape), N_nb[..., 0]
