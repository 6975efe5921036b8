"""Many policies solved once each: the policy zoo of driver characters, and the solves of a calibration.

Every policy file is named by the hash of its MDP settings and its TPM (``<name>-<key>.npz``), so a
finished policy is never solved again and a killed sweep resumes where it stopped.  Solves run on the
execution layer (:mod:`policy_tools.execution`): a task gets the MDP, the TPM and (warm starts, as a calibration
asks, but for the first job on its grid) that first job's solution to start from, and returns the solved policy,
which this process writes (atomically), so workers on other machines need no shared folder.

A zoo folder holds ``index.json``: every policy with its role, weights, TPM hash and solve report.  A
*selector* ``ZOO@key=value[,key=value]`` (e.g. ``zoo@alpha_agg=0.01``) names the one policy of a role
in a zoo whose weights match.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .version import __version__
from .cache import writable
from .execution import executor
from .mdp import MDPConfig
from .npzfile import sha256_of
from .tpm import TPM

if TYPE_CHECKING:  # the look-up's module loads numba: imported where a policy file is read
    from .policy import Policy

INDEX = "index.json"
#: what a zoo folder holds: its index and policy files named <name>-<key>.npz (and their temporary files)
_ZOO_FILE = re.compile(r"index\.json(\.tmp)?|[\w.-]+-[0-9a-f]{16}\.npz(\.\d+\.tmp)?")
CHARACTER = {"lkv": "alpha_agg", "lcv": "beta_agg"}


class ZooError(ValueError):
    """A selector that names no policy, or more than one (the message lists what the zoo holds)."""


def policy_key(cfg: MDPConfig, tpm_digest: str) -> str:
    return hashlib.sha256((json.dumps(cfg.to_dict(), sort_keys=True) + tpm_digest + __version__).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Job:
    cfg: MDPConfig
    tpm: TPM
    tpm_file: Path | None = None  # where the TPM came from (its sha256 goes into the policy), if a file


def _init(threads: int) -> None:
    import numba

    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))


def _solve(args: tuple[MDPConfig, TPM, str, str, str, tuple | None]) -> Policy:
    from .defaults import solve_policy

    *job, start = args
    return solve_policy(*job, progress=False, start=start)


def _same_grid(cfg: MDPConfig) -> str:
    """Jobs with the same key share a state grid and actions: one's solution is a start for another's."""
    d = cfg.to_dict()
    return json.dumps([cfg.role, d["grid"], d["actions"]], sort_keys=True)


def _starts(jobs: list[Job], paths: list[Path], todo: list[int]) -> tuple[list[int], dict[int, int]]:
    """Which missing jobs are solved first, from scratch, and which start from another's solution: each job's
    *anchor* is the first job in the list on its grid (see :func:`_same_grid`); a job whose anchor is another
    starts from that anchor's solution (0.60-0.72x the products of a cold solve, default grids, comfort, safety or
    lane-change weights 0.5-2x apart; but 1.2-1.3x for alpha_agg 0.01 and 0.02 from 0: measured).  Fixed by the
    list alone, so the policies do not depend on which worker ran what."""
    first: dict[str, int] = {}
    anchor = {i: first.setdefault(_same_grid(jobs[i].cfg), i) for i in range(len(jobs))}
    cold = [i for i in todo if paths[anchor[i]] == paths[i]]
    return cold, {i: anchor[i] for i in todo if paths[anchor[i]] != paths[i]}


def solve_many(jobs: list[Job], folder: Path, scheduler: str | None = None, workers: int | None = None,
               progress: bool = True, warm: bool = False) -> list[Path]:
    """The policy file of every job in ``folder``, solving the missing ones (in parallel).  ``warm``: the first
    job of each grid is solved first, the others from its solution (see :func:`_starts`; a calibration's folds and
    candidates gain, a sweep along the character weight does not, measured), else every solve starts cold."""
    from tqdm import tqdm

    from .defaults import tpm_digest

    writable(folder)
    digests = {id(j.tpm): tpm_digest(j.tpm) for j in jobs}
    paths = [folder / f"{j.cfg.name or j.cfg.role}-{policy_key(j.cfg, digests[id(j.tpm)])}.npz" for j in jobs]
    todo, seen = [], set()
    for i, p in enumerate(paths):  # each missing file once, even if several jobs name it
        if not p.is_file() and p not in seen:
            seen.add(p)
            todo.append(i)
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="solve", unit="policy", disable=not progress)
    if todo:
        cpus = os.cpu_count() or 1
        n = workers or (min(2, cpus) if scheduler is None else None)
        cold, warm_from = _starts(jobs, paths, todo) if warm else (todo, {})

        def pool(size: int):  # locally no more workers than jobs, the cores shared among them
            k = n if scheduler else max(1, min(n, size))
            return executor(scheduler, k, _init, (max(1, cpus // (k or cpus)),), start="forkserver")

        def solve(ex, wave: list[int], starts: dict[int, tuple]) -> None:
            if not wave:
                return
            args = [(jobs[i].cfg, jobs[i].tpm, digests[id(jobs[i].tpm)],
                     sha256_of(jobs[i].tpm_file) if jobs[i].tpm_file else "",
                     jobs[i].tpm_file.name if jobs[i].tpm_file else "", starts.get(i)) for i in wave]
            for i, pol in zip(wave, ex.map(_solve, args)):
                pol.save(paths[i])
                bar.update(1)

        if scheduler is None and cold and warm_from and len(cold) < n:  # the first solves alone: every core for them
            with pool(len(cold)) as ex:
                solve(ex, cold, {})
            cold = []
        with pool(len(cold) + len(warm_from)) as ex:
            solve(ex, cold, {})
            solutions = {paths[a]: _solution(paths[a]) for a in set(warm_from.values())}  # on file now
            solve(ex, list(warm_from), {i: solutions[paths[a]] for i, a in warm_from.items()})
    bar.close()
    return paths


def _solution(path: Path) -> tuple:
    """(action table, value) of a policy file: a start for its neighbours' solves."""
    from .policy import Policy

    pol = Policy.load(path, compiled=False)
    return pol.table, pol.value


def _entry(path: Path, pol: Policy, digest: str) -> dict[str, Any]:
    rep = pol.meta.get("solver", {})
    return {"file": path.name, "role": pol.role, "name": pol.cfg.name, "weights": dict(pol.cfg.weights),
            "tpm_sha256": pol.meta.get("tpm_sha256", ""), "tpm_digest": digest,
            "converged": rep.get("converged"), "iterations": len(rep.get("iterations", [])), "wall_s": rep.get("wall_s")}


def write_index(folder: Path) -> list[dict[str, Any]]:
    """Rewrite ``index.json`` from the policy files in the folder (atomically)."""
    from .policy import Policy

    entries = []
    for p in sorted(folder.glob("*.npz")):
        pol = Policy.load(p)
        entries.append(_entry(p, pol, pol.meta.get("tpm_digest", "")))
    tmp = folder / (INDEX + ".tmp")
    try:
        tmp.write_text(json.dumps({"policies": entries}, indent=1) + "\n")
        tmp.replace(folder / INDEX)
    except BaseException:  # a full disk: the previous index stays, no partial file
        tmp.unlink(missing_ok=True)
        raise
    return entries


def sweep(roles: list[str], characters: dict[str, list[float]], weights: dict[str, float], folder: Path,
          scheduler: str | None = None, workers: int | None = None, progress: bool = True,
          configs: dict[str, Path] | None = None) -> list[dict[str, Any]]:
    """Solve the default MDP of each role for every value of its character weight (alpha_agg for the
    LKV, beta_agg for the LCV; an LKV policy does not depend on beta_agg, so an alpha x beta grid of
    characters needs one solve per value, not per cell), with ``weights`` changed; returns the index.
    ``configs`` replaces a role's default MDP configuration file."""
    from .defaults import config_path, tpm_path
    from .solve_checks import check_compatible, check_memory

    dropped = [r for r, values in characters.items() if values and r not in roles]
    if dropped:  # given, but for a role that is not swept: refused rather than ignored
        raise ValueError(f"--{CHARACTER[dropped[0]].replace('_', '-')} is for the {dropped[0].upper()}, which --role "
                         f"{','.join(roles)} does not sweep")
    jobs = []
    used: set[str] = set()
    for role in roles:
        cfg_file = (configs or {}).get(role) or config_path(role)
        base = MDPConfig.load(cfg_file)
        own = {k: v for k, v in weights.items() if k in base.weights}
        used |= set(own)
        tpm = TPM.load(tpm_path(role))
        check_compatible(base, tpm, str(cfg_file), str(tpm_path(role)))
        check_memory(base, tpm, str(cfg_file))
        for w in characters.get(role) or [base.weights[CHARACTER[role]]]:
            cfg = base.with_weights(**own, **{CHARACTER[role]: w})
            jobs.append(Job(MDPConfig.from_dict({**cfg.to_dict(), "name": role}), tpm, tpm_path(role)))
    unused = sorted(set(weights) - used)
    if unused:
        raise ValueError(f"--weights {', '.join(unused)}: no MDP of --role {','.join(roles)} has this weight")
    solve_many(jobs, folder, scheduler, workers, progress)
    return write_index(folder)


def is_zoo_folder(folder: Path) -> bool:
    """True when every file in ``folder`` is a zoo's own (a sweep resumes there)."""
    return all(_ZOO_FILE.fullmatch(p.name) and p.is_file() for p in folder.iterdir())


def select(spec: str, role: str) -> Path:
    """The policy file named by ``ZOO@key=value[,key=value]`` for ``role``."""
    folder, _, query = spec.partition("@")
    index = Path(folder) / INDEX
    if not index.is_file():
        raise ZooError(f"{spec}: {index} does not exist (run policy-tools sweep --out {folder} first)")
    want = {}
    for item in filter(None, query.split(",")):
        k, eq, v = item.partition("=")
        try:
            want[k.strip()] = float(v)
        except ValueError:
            raise ZooError(f"{spec}: {item!r} is not key=number") from None
        if not eq:
            raise ZooError(f"{spec}: {item!r} is not key=number")
    entries = [e for e in json.loads(index.read_text())["policies"] if e["role"] == role]
    hits = [e for e in entries if all(k in e["weights"] and abs(e["weights"][k] - v) <= 1e-12 * max(1, abs(v))
                                      for k, v in want.items())]
    if len(hits) != 1:
        have = "; ".join(", ".join(f"{k}={e['weights'][k]:g}" for k in sorted(want) if k in e["weights"]) or e["file"]
                         for e in entries) or "none"
        raise ZooError(f"{spec}: {'no' if not hits else len(hits)} {role.upper()} policies match "
                       f"(the zoo's {role.upper()} policies: {have})")
    return Path(folder) / hits[0]["file"]
