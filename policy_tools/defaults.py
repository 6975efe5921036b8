"""The models shipped with the project: default TPMs (derived from real NGSIM data), default MDP
configurations, and default policies solved on first use and cached.

The shipped TPMs are re-derived from the data by ``policy-tools defaults --check`` (exact comparison),
or rewritten by ``policy-tools defaults --write``.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .data.interactions import ExtractSettings, tpm_samples
from .mdp import MDPConfig
from .npzfile import sha256_of
from .policy import Policy
from .solver import policy_iteration
from .sources import collect
from .tpm import DEFAULT_COND_AXES, DEFAULT_OUT_AX, DEFAULT_OUT_AY, TPM, Axis, Smoothing, build

MODELS = Path(__file__).parent / "models"
REPO = Path(__file__).resolve().parent.parent
#: where the real data lies in this project's development layout (override with LANE_CHANGE_DATA)
DEFAULT_DATA = REPO.parent / "shared" / "data"
DEFAULT_SOURCES = {"commonroad": ["commonroad_ngsim"],
                   "ngsim": ["ngsim/i80_0400-0415_smoothed_0p5s_first-minute_entrants-before-20s.csv"]}
STEP_S = 0.5  # the default MDPs' dt


def data_dir() -> Path:
    return Path(os.environ.get("LANE_CHANGE_DATA", DEFAULT_DATA))


def tpm_path(role: str) -> Path:
    return MODELS / f"{role}_tpm.npz"


def config_path(role: str, character: str = "") -> Path:
    return MODELS / (f"{role}_{character}.yaml" if character else f"{role}.yaml")


def build_tpm_from(role: str, ngsim: list[str], commonroad: list[str], step_s: float = STEP_S,
                   settings: ExtractSettings = ExtractSettings(), smoothing: Smoothing = Smoothing(),
                   cond_axes: tuple[Axis, Axis, Axis] = DEFAULT_COND_AXES, out_ax: Axis = DEFAULT_OUT_AX,
                   out_ay: Axis | None = None, root: Path | None = None, bags: list[str] = ()) -> TPM:
    """Read the sources, extract interactions and build the role's TPM with full provenance."""
    interactions, records = collect(ngsim, commonroad, settings, root, bags)
    samples = tpm_samples(interactions, role, step_s)
    prov: dict[str, Any] = {
        "built_by": f"policy_tools {__version__}",
        "sources": records,
        "interactions": len(interactions),
        "samples": len(samples),
        "step_s": step_s,
        "extraction": settings.to_dict(),
    }
    return build(samples, role, cond_axes, out_ax, out_ay if out_ay is not None else (DEFAULT_OUT_AY if role == "lkv" else None),
                 smoothing, prov)


def derive_default_tpm(role: str, data: Path | None = None) -> TPM:
    data = data or data_dir()
    if not data.is_dir():
        raise FileNotFoundError(f"{data}: the NGSIM data folder is missing (set LANE_CHANGE_DATA)")
    return build_tpm_from(role, [str(data / p) for p in DEFAULT_SOURCES["ngsim"]],
                          [str(data / p) for p in DEFAULT_SOURCES["commonroad"]], root=data)


def check_defaults(data: Path | None = None) -> list[str]:
    """Re-derive the shipped TPMs; returns a list of differences (empty when they match)."""
    problems = []
    for role in ("lkv", "lcv"):
        fresh = derive_default_tpm(role, data)
        shipped = TPM.load(tpm_path(role))
        for name in ("counts", "probs", "n_nb"):
            a, b = getattr(fresh, name), getattr(shipped, name)
            if a.shape != b.shape or not np.allclose(a, b, rtol=0, atol=1e-12):
                problems.append(f"{tpm_path(role).name}: array '{name}' differs from the re-derived TPM")
        fs = {s["file"]: s["sha256"] for s in fresh.provenance["sources"]}
        ss = {s["file"]: s["sha256"] for s in shipped.provenance.get("sources", [])}
        if fs != ss:
            problems.append(f"{tpm_path(role).name}: source files or their sha256 differ from the data folder")
    return problems


def cache_dir() -> Path:
    return Path(os.environ.get("LANE_CHANGE_CACHE", Path.home() / ".cache" / "lane_change_sim"))


def solve_to_policy(cfg: MDPConfig, tpm: TPM, tpm_file: Path | str, progress: bool = True) -> Policy:
    result = policy_iteration(cfg, tpm, progress=progress)
    meta = {"tpm_sha256": sha256_of(tpm_file), "tpm_file": Path(tpm_file).name, "solver": result.report,
            "built_by": f"policy_tools {__version__}"}
    return Policy(cfg, result.policy, result.value, meta)


def default_policy(role: str, character: str = "", progress: bool = True) -> Path:
    """Path of the default policy for ``role`` (and driver character), solving and caching it if needed."""
    cfg_file = config_path(role, character)
    if not cfg_file.is_file():
        raise FileNotFoundError(f"{cfg_file}: no default MDP configuration for role {role!r} character {character!r}")
    key = hashlib.sha256(cfg_file.read_bytes() + sha256_of(tpm_path(role)).encode() + __version__.encode()).hexdigest()[:16]
    out = cache_dir() / f"{cfg_file.stem}-{key}.npz"
    if not out.is_file():
        cfg = MDPConfig.load(cfg_file)
        solve_to_policy(cfg, TPM.load(tpm_path(role)), tpm_path(role), progress).save(out)
    return out
