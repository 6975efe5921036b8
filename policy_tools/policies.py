"""Which policy file a driver's policy option names: a ``.npz`` file, a zoo selector ``ZOO@key=value`` or a
default character (solved and cached on first use); and the cached solve of any MDP against any TPM."""
from __future__ import annotations

from pathlib import Path

from .cache import policies_dir
from .defaults import OnIteration, default_policy, default_policy_file
from .mdp import MDPConfig
from .tpm import TPM

# the zoo is imported where used: it loads numba (0.3-0.9 s), which a node resolving a default policy never needs


def is_selector(spec: str) -> bool:
    """Whether a policy option names a zoo's policy (``ZOO@key=value``)."""
    return "@" in spec and not spec.endswith(".npz")


def unsolved_policy(role: str, spec: str) -> Path | None:
    """The cache file that :func:`resolve_policy` would first have to solve for ``spec``, or None when the
    policy is ready (a file, a zoo selector or a default character already solved)."""
    if spec.endswith(".npz") or is_selector(spec):
        return None
    out = default_policy_file(role, spec)
    return None if out.is_file() else out


def resolve_policy(role: str, spec: str, progress: bool = False, on_iteration: OnIteration | None = None) -> Path:
    """A policy file from a driver's policy option: a ``.npz`` file, a zoo selector ``ZOO@key=value`` or
    a default character ('' neutral, 'aggressive', 'conservative', 'calibrated'; solved and cached on first use)."""
    if spec.endswith(".npz"):
        return Path(spec)
    if is_selector(spec):
        from .zoo import select

        return select(spec, role)
    return default_policy(role, spec, progress, on_iteration)


def cached_policy(cfg: MDPConfig, tpm: TPM, progress: bool = False) -> Path:
    """The policy of ``cfg`` against ``tpm``, solved once and kept in the cache under a name made of the
    hash of both (so a finished solve is never repeated)."""
    from .zoo import Job, solve_many

    return solve_many([Job(cfg, tpm)], policies_dir(), workers=1, progress=progress)[0]
