"""Monte Carlo evaluation of decision-maker pairs (the paper's Sec. IV-C, Tables II-III).

Every pair and condition runs the same seeds.  Drivers are named ``sdp`` (optionally ``sdp:aggressive``
or ``sdp:conservative``, ``sdp:/path/policy.npz`` or a zoo selector ``sdp:ZOO@alpha_agg=0.01``),
``idm`` (LKV), ``gt`` (LCV), ``scripted:conservative|aggressive|constant`` and the peers run by their own
libraries, ``sumo:lc2013``, ``sumo:sl2015`` (either role), ``highway:idm`` (LKV), ``highway:mobil`` (LCV), each with
``@key=value`` parameters (:mod:`sim_bridge.core.peers`).  Runs are spread over
worker processes or a Dask cluster (:mod:`policy_tools.execution`).
"""
from __future__ import annotations

from dataclasses import replace
from functools import lru_cache
from typing import Any, Iterable

import numpy as np
from tqdm import tqdm

from policy_tools.checks import require_memory
from policy_tools.policies import resolve_policy
from policy_tools.execution import executor

from ..core import metrics
from ..core.drivers import GtDriver, IdmDriver, ScriptedDriver, SdpDriver
from ..core.peers import PEERS, is_peer, make_peer, pair
from ..core.scenario import ScenarioConfig, Simulation, initial_conditions, summarize

LKV_CHOICES = ("idm", "sdp", "scripted", *(p for p, roles in PEERS.items() if "lkv" in roles))
LCV_CHOICES = ("gt", "sdp", "scripted", *(p for p, roles in PEERS.items() if "lcv" in roles))
#: memory a run's result takes until the tables are made (measured: 4.6 KiB kept, 5.2 KiB at the peak)
RUN_BYTES = 8 * 1024


def check_runs(n_pairs: int, n_conditions: int, runs: int, option: str = "runs") -> None:
    """At least one run, and all runs' results within the memory budget (``option`` names ``runs``)."""
    if runs < 1:
        raise ValueError(f"{option} must be at least 1, got {runs}")
    total = n_pairs * n_conditions * runs
    require_memory(total * RUN_BYTES, f"{option} {runs}: {total:,} runs ({n_pairs} pairs x {n_conditions} "
                                      f"conditions) at ~{RUN_BYTES // 1024} KiB of results each")


@lru_cache(maxsize=16)
def _policy(role: str, spec: str):
    from policy_tools import load_policy

    return load_policy(resolve_policy(role, spec))


def make_driver(role: str, name: str, lookup: str = "linear", decision_dt: float = ScenarioConfig.decision_dt):
    """A driver from its name (see the module docstring); ``decision_dt`` is the period a peer's library steps."""
    if is_peer(name):
        return make_peer(role, name, decision_dt)
    kind, _, arg = name.partition(":")
    if kind == "sdp":
        pol = _policy(role, arg)
        pol.lookup = lookup
        return SdpDriver(pol, role)
    if kind == "idm":
        return IdmDriver(role=role)
    if kind == "gt":
        return GtDriver(role=role)
    if kind == "scripted":
        return ScriptedDriver.profile(role, arg or "constant")
    raise ValueError(f"unknown decision-maker {name!r} for the {role.upper()} (choose sdp, idm, gt, scripted or "
                     f"a peer: {', '.join(PEERS)})")


def run_one(lkv: str, lcv: str, seed: int, cfg: ScenarioConfig, keep_trace: bool = False) -> dict[str, Any]:
    sim = Simulation(make_driver("lkv", lkv, decision_dt=cfg.decision_dt), make_driver("lcv", lcv, decision_dt=cfg.decision_dt),
                     initial_conditions(seed, cfg.condition), cfg, seed)
    sim.run()
    out = summarize(sim.trace, {"seed": seed, "models": {"lkv": lkv, "lcv": lcv},
                                "initial": vars(sim.ic)})
    if keep_trace:
        out["trace"] = {"t": np.array(sim.trace.t), "lkv": sim.trace.arrays("lkv"), "lcv": sim.trace.arrays("lcv"),
                        "cmd_lkv": np.array(sim.trace.cmds["lkv"]), "cmd_lcv": np.array(sim.trace.cmds["lcv"])}
    return out


def resolve(role: str, name: str) -> str:
    """The driver name with an SDP character resolved to its policy file (solved now if needed), so that
    worker processes, here or on other machines, only load files."""
    kind, _, arg = name.partition(":")
    if kind != "sdp" or arg.endswith(".npz"):
        return name
    return f"sdp:{resolve_policy(role, arg)}"


def _chunk(args: tuple[str, str, str, str, list[int], ScenarioConfig]) -> list[dict[str, Any]]:
    lkv, lcv, lkv_drv, lcv_drv, seeds, cfg = args
    out = []
    for s in seeds:
        r = run_one(lkv_drv, lcv_drv, s, cfg)
        r["models"] = {"lkv": lkv, "lcv": lcv}
        out.append(r)
    return out


def run_batch(pairs: Iterable[tuple[str, str]], conditions: Iterable[str], runs: int, seed: int,
              cfg: ScenarioConfig = ScenarioConfig(), workers: int | None = None, progress: bool = True,
              scheduler: str | None = None) -> dict[tuple[str, str, str], list[dict[str, Any]]]:
    """All runs of every (pair, condition); the same seeds ``seed .. seed + runs - 1`` for each, on the
    local process pool or a Dask cluster (``scheduler``, see :mod:`policy_tools.execution`)."""
    pairs, conditions = list(pairs), list(conditions)
    check_runs(len(pairs), len(conditions), runs)
    drivers = {}
    for lkv, lcv in pairs:  # resolve (and solve, if needed) the policies once, before any worker starts
        drivers[lkv, lcv] = (resolve("lkv", lkv), resolve("lcv", lcv))
        # a bad name, a missing library or two SUMO drivers that cannot share a world fail here, not in a worker
        pair(make_driver("lkv", drivers[lkv, lcv][0], decision_dt=cfg.decision_dt),
             make_driver("lcv", drivers[lkv, lcv][1], decision_dt=cfg.decision_dt))
    out: dict[tuple[str, str, str], list[dict[str, Any]]] = {(a, b, c): [] for a, b in pairs for c in conditions}
    bar = tqdm(total=len(pairs) * len(conditions) * runs, desc="evaluate", unit="run", disable=not progress)
    with executor(scheduler, workers) as ex:
        chunk = max(1, min(50, runs // (4 * ex.workers) or 1))  # 50-run tasks: tried 25 and 250 on Dask, both slower
        jobs, keys = [], []
        for lkv, lcv in pairs:
            for cond in conditions:
                c = replace(cfg, condition=cond)
                for s0 in range(seed, seed + runs, chunk):
                    jobs.append((lkv, lcv, *drivers[lkv, lcv], list(range(s0, min(s0 + chunk, seed + runs))), c))
                    keys.append((lkv, lcv, cond))
        try:
            for key, res in zip(keys, ex.map(_chunk, jobs)):
                out[key] += res
                bar.update(len(res))
        finally:
            bar.close()
    return out


def aggregate(lkv: str, lcv: str, condition: str, runs: list[dict[str, Any]]) -> dict[str, Any]:
    """One results.csv row: collision rate with its 95 % Wilson interval, means, jerk extremes."""
    n = len(runs)
    k = sum(r["collision"] for r in runs)
    lo, hi = metrics.wilson_interval(k, n)
    M = {key: np.array([r["metrics"][key] if r["metrics"][key] is not None else np.nan for r in runs], float)
         for key in runs[0]["metrics"]}
    row: dict[str, Any] = {"lkv": lkv, "lcv": lcv, "condition": condition, "runs": n, "collisions": k,
                           "collision_rate": k / n, "collision_ci_low": lo, "collision_ci_high": hi}
    for role in ("lkv", "lcv"):
        m, a, b = metrics.mean_ci(M[f"{role}_mean_speed"])
        row.update({f"{role}_mean_speed": m, f"{role}_mean_speed_ci_low": a, f"{role}_mean_speed_ci_high": b})
        row[f"{role}_jerk_min"] = float(np.nanmin(M[f"{role}_jerk_min"]))
        row[f"{role}_jerk_max"] = float(np.nanmax(M[f"{role}_jerk_max"]))
        row[f"{role}_jerk_rms"] = float(np.sqrt(np.nanmean(M[f"{role}_jerk_rms"] ** 2)))
    m, a, b = metrics.mean_ci(M["mean_distance"])
    row.update({"mean_distance": m, "mean_distance_ci_low": a, "mean_distance_ci_high": b})
    row["min_distance"] = float(np.nanmin(M["min_distance"]))
    row["lane_change_rate"] = sum(r["lane_change_completed"] for r in runs) / n
    row["off_road_rate"] = sum(r["end_reason"] == "off_road" for r in runs) / n
    lct = [r["lane_change_time"] for r in runs if r["lane_change_time"] is not None]
    row["lane_change_time"] = float(np.mean(lct)) if lct else float("nan")
    row["dt"] = runs[0]["metrics"]["dt"]
    row |= merge_statistics(M["gap_at_crossing"], M["min_thw_after_crossing"])
    return row


def merge_statistics(gap: np.ndarray, thw: np.ndarray) -> dict[str, float]:
    """Gap at the lane-line crossing and smallest post-crossing time headway over the runs that crossed:
    median, 5th percentile, share of headways under 0.5 s."""
    ok = np.isfinite(gap) & np.isfinite(thw)
    g, h = gap[ok], thw[ok]
    nan = float("nan")
    return {"crossed_rate": float(ok.mean()) if len(ok) else nan,
            "gap_median": float(np.median(g)) if len(g) else nan, "gap_p5": float(np.percentile(g, 5)) if len(g) else nan,
            "thw_median": float(np.median(h)) if len(h) else nan, "thw_p5": float(np.percentile(h, 5)) if len(h) else nan,
            "thw_under_0_5": float(np.mean(h < 0.5)) if len(h) else nan}
