"""The models shipped with the project: default TPMs (derived from real NGSIM data), default MDP
configurations, and default policies solved on first use and cached.

The shipped TPMs are built from every usable real source in ``../shared/data`` (US-101 in both CommonRoad
folders, I-80), each real lane change counted once, with the smoothing chosen by grouped cross-validation;
``policy-tools defaults`` re-derives them and compares exactly (``--write`` rewrites them).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import sys
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from .version import __version__
from .cache import held, policies_dir, writable
from .data.interactions import ExtractSettings, tpm_samples
from .data.tracks import DataError
from .mdp import MDPConfig
from .npzfile import sha256_of
from .tpm import DEFAULT_COND_AXES, DEFAULT_OUT_AX, DEFAULT_OUT_AY, TPM, Axis, Samples, Smoothing, build

if TYPE_CHECKING:  # the solver, the policy look-up and the data readers are imported where used (slow imports)
    from .policy import Policy
    from .sources import Collection

MODELS = Path(__file__).parent / "models"
REPO = Path(__file__).resolve().parent.parent
#: where the real data lies in this project's development layout (override with LANE_CHANGE_DATA)
DEFAULT_DATA = REPO.parent / "shared" / "data"
#: every usable real source (the Peachtree excerpt is an arterial with 80 ft of road: its README calls it a
#: parser fixture, not data for modelling)
DEFAULT_SOURCES = {"commonroad": ["commonroad_ngsim", "commonroad_ngsim_extra"],
                   "ngsim": ["ngsim/i80_0400-0415_smoothed_0p5s_first-minute_entrants-before-20s.csv"]}
#: not recorded traffic (``commonroad_ngsim/README.md``, "Excluded on purpose"): "critical" variants whose
#: trajectories were edited by 0.1-2.5 m, and a scenario "optimized towards criticality"
EXCLUDED = {"USA_US101-3_3_T-1.xml": "critical variant (commonroad-io test scenario), trajectories edited",
            "USA_US101-3_5_T-1.xml": "critical variant, trajectories edited",
            "USA_US101-6_2_T-1.xml": "critical variant, trajectories edited",
            "USA_US101-32_1_T-1.xml": "optimized towards criticality"}
STEP_S = 0.5  # the default MDPs' dt
#: a solve's progress callback: it gets each policy iteration's record (see policy_tools.solver)
OnIteration = Callable[[dict[str, Any]], None]
CV_FOLDS = 5  # grouped folds that choose the shipped TPMs' smoothing


def data_dir() -> Path:
    return Path(os.environ.get("LANE_CHANGE_DATA", DEFAULT_DATA))


HUMAN_REFERENCE = MODELS / "human_reference.json"


def tpm_path(role: str) -> Path:
    return MODELS / f"{role}_tpm.npz"


def config_path(role: str, character: str = "") -> Path:
    return MODELS / (f"{role}_{character}.yaml" if character else f"{role}.yaml")


def build_tpm_from(role: str, ngsim: list[str], commonroad: list[str], step_s: float = STEP_S,
                   settings: ExtractSettings = ExtractSettings(), smoothing: Smoothing | None = Smoothing(),
                   cond_axes: tuple[Axis, Axis, Axis] = DEFAULT_COND_AXES, out_ax: Axis = DEFAULT_OUT_AX,
                   out_ay: Axis | None = None, root: Path | None = None, bags: list[str] = (),
                   exclude: dict[str, str] | None = None, cv_folds: int = CV_FOLDS) -> TPM:
    """Read the sources, extract the unique interactions and build the role's TPM with full provenance.
    ``smoothing=None`` chooses it by grouped ``cv_folds``-fold cross-validation (recorded in the file)."""
    from .validation import TpmAxes, cross_validate

    col = collection(tuple(ngsim), tuple(commonroad), settings, root, tuple(bags), frozenset(exclude or ()))
    per = [tpm_samples([it], role, step_s) for it in col.interactions]
    samples = Samples.concat(per)
    if len(samples) == 0:
        raise DataError(no_samples_message(col, step_s))
    out_ay = out_ay if out_ay is not None else (DEFAULT_OUT_AY if role == "lkv" else Axis("ay", 0.0, 0.0, 1))
    prov: dict[str, Any] = {
        "built_by": f"policy_tools {__version__}",
        "sources": col.records,
        "interactions": len(col.interactions),
        "interactions_by_folder": col.per_folder(),
        "groups": len(set(col.groups)),
        "samples": len(samples),
        "step_s": step_s,
        "extraction": settings.to_dict(),
    }
    if exclude:
        prov["excluded"] = dict(exclude)
    if smoothing is None:
        v = cross_validate(per, col.groups, TpmAxes(role, tuple(cond_axes), out_ax, out_ay), cv_folds)
        smoothing = v.chosen.smoothing
        prov["smoothing_cv"] = v.to_dict()
    return build(samples, role, cond_axes, out_ax, out_ay, smoothing, prov)


@lru_cache(maxsize=4)
def collection(ngsim: tuple[str, ...], commonroad: tuple[str, ...], settings: ExtractSettings, root: Path | None,
                bags: tuple[str, ...], exclude: frozenset[str]) -> Collection:
    """The sources' unique interactions (kept for the next role or the human reference in this process)."""
    from .sources import collect

    return collect(list(ngsim), list(commonroad), settings, root, list(bags), exclude)


def no_samples_message(col, step_s: float) -> str:
    """Why a set of sources gave no TPM sample, naming the files and the step."""
    files = ", ".join(r["file"] for r in col.records) or "no file"
    if not col.interactions:
        return (f"no TPM samples: the sources gave no confirmed lane change with a target-lane follower "
                f"({files})")
    return (f"no TPM samples: {len(col.interactions)} interactions, but none spans one step of --step {step_s} s "
            f"at the data's time step (the step must be a multiple of the data's sampling period)")


def default_sources(data: Path) -> tuple[list[str], list[str]]:
    """(NGSIM files, CommonRoad folders) of the shipped TPMs in ``data``."""
    return [str(data / p) for p in DEFAULT_SOURCES["ngsim"]], [str(data / p) for p in DEFAULT_SOURCES["commonroad"]]


def derive_default_tpm(role: str, data: Path | None = None) -> TPM:
    data = data or data_dir()
    if not data.is_dir():
        raise FileNotFoundError(f"{data}: the NGSIM data folder is missing (set LANE_CHANGE_DATA)")
    ngsim, commonroad = default_sources(data)
    return build_tpm_from(role, ngsim, commonroad, root=data, exclude=EXCLUDED, smoothing=None)


def load_human_reference() -> dict[str, np.ndarray]:
    ref = json.loads(HUMAN_REFERENCE.read_text())
    return {k: np.array([r[k] for r in ref["interactions"]], float) for k in ("gap", "thw")}


#: re-derived numbers equal the shipped ones to this relative tolerance: the same data and code give the same
#: numbers up to the last bits, which numpy/scipy versions may round differently (measured: 2e-12 relative)
REDERIVE_RTOL = 1e-9


def same_numbers(a: Any, b: Any) -> bool:
    """JSON-like values equal, floats within ``REDERIVE_RTOL``."""
    if isinstance(a, float) or isinstance(b, float):
        return isinstance(a, (int, float)) and isinstance(b, (int, float)) and math.isclose(a, b, rel_tol=REDERIVE_RTOL)
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same_numbers(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same_numbers(x, y) for x, y in zip(a, b))
    return a == b


def check_defaults(data: Path | None = None) -> list[str]:
    """Re-derive the shipped TPMs; returns a list of differences (empty when they match).  The human reference is
    checked by :func:`sim_bridge.evaluation.human_reference.check_human_reference`."""
    problems = []
    for role in ("lkv", "lcv"):
        fresh = derive_default_tpm(role, data)
        shipped = TPM.load(tpm_path(role))
        for name in ("counts", "probs", "n_nb"):
            a, b = getattr(fresh, name), getattr(shipped, name)
            if a.shape != b.shape or not np.allclose(a, b, rtol=REDERIVE_RTOL, atol=1e-12):
                problems.append(f"{tpm_path(role).name}: array '{name}' differs from the re-derived TPM")
        if fresh.smoothing != shipped.smoothing:
            problems.append(f"{tpm_path(role).name}: smoothing {vars(shipped.smoothing)} differs from the re-derived "
                            f"{vars(fresh.smoothing)}")
        fs = {s["file"]: s["sha256"] for s in fresh.provenance["sources"]}
        ss = {s["file"]: s["sha256"] for s in shipped.provenance.get("sources", [])}
        if fs != ss:
            problems.append(f"{tpm_path(role).name}: source files or their sha256 differ from the data folder")
    return problems


def solve_policy(cfg: MDPConfig, tpm: TPM, digest: str, tpm_sha256: str = "", tpm_name: str = "",
                 progress: bool = True, on_iteration: OnIteration | None = None,
                 start: tuple[np.ndarray, np.ndarray] | None = None) -> Policy:
    """Solve ``cfg`` against ``tpm``; the policy records the TPM's content hash (and file sha256 and name).
    ``on_iteration`` gets every iteration's record as it ends (progress for a caller without a terminal bar);
    ``start`` is a solved neighbour's (action table, value) to start from (``solver.warm_start``)."""
    from .policy import Policy
    from .solver import policy_iteration, warm_start

    start = None if start is None else warm_start(cfg, *start)
    result = policy_iteration(cfg, tpm, progress=progress, on_iteration=on_iteration, start=start)
    meta = {"tpm_sha256": tpm_sha256, "tpm_file": tpm_name, "tpm_digest": digest, "solver": result.report,
            "built_by": f"policy_tools {__version__}"}
    return Policy(cfg, result.policy, result.value, meta)


def solve_to_policy(cfg: MDPConfig, tpm: TPM, tpm_file: Path | str, progress: bool = True,
                    on_iteration: OnIteration | None = None) -> Policy:
    return solve_policy(cfg, tpm, tpm_digest(tpm), sha256_of(tpm_file), Path(tpm_file).name, progress, on_iteration)


def default_policy_file(role: str, character: str = "") -> Path:
    """Where the default policy of ``role`` (and driver character) is cached, solved or not."""
    cfg_file = config_path(role, character)
    if not cfg_file.is_file():
        raise FileNotFoundError(f"{cfg_file}: no default MDP configuration for role {role!r} character {character!r}")
    key = hashlib.sha256(cfg_file.read_bytes() + sha256_of(tpm_path(role)).encode() + __version__.encode()).hexdigest()[:16]
    return policies_dir() / f"{cfg_file.stem}-{key}.npz"


def default_policy(role: str, character: str = "", progress: bool = True, on_iteration: OnIteration | None = None) -> Path:
    """Path of the default policy for ``role`` (and driver character), solving and caching it if needed."""
    out = default_policy_file(role, character)
    if not out.is_file():
        writable(out.parent)  # before the solve, not after it
        # two processes that need it at once (two runs started on an empty cache) solve it once: the second waits
        # for the first's file
        with held(out.with_suffix(".lock"), lambda: _say_waiting(out, progress, on_iteration)):
            if not out.is_file():
                cfg = MDPConfig.load(config_path(role, character))
                solve_to_policy(cfg, TPM.load(tpm_path(role)), tpm_path(role), progress, on_iteration).save(out)
    return out


def _say_waiting(out: Path, progress: bool, on_iteration: OnIteration | None) -> None:
    if progress or on_iteration is not None:
        print(f"another process is solving {out.name}: waiting for it", file=sys.stderr, flush=True)


def tpm_digest(tpm: TPM) -> str:
    """A content hash of a TPM: its axes, smoothing and arrays (not its provenance)."""
    h = hashlib.sha256()
    h.update(json.dumps({"role": tpm.role, "axes": [a.to_list() for a in (*tpm.cond_axes, tpm.out_ax, tpm.out_ay)],
                         "smoothing": vars(tpm.smoothing)}, sort_keys=True).encode())
    for arr in (tpm.counts, tpm.probs, tpm.n_nb):
        h.update(np.ascontiguousarray(arr, np.float64).tobytes())
    return h.hexdigest()
