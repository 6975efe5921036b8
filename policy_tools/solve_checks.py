"""What a solve checks before it loads the solver (numba, scipy) or allocates anything: that the TPM is the
opponent model its MDP needs, and that the solver's arrays fit in the memory budget.  A refused solve costs
the interpreter's start and these checks, not the compiled solver's import (about 0.5 s)."""
from __future__ import annotations

import math

from .checks import require_memory
from .mdp import ConfigError, MDPConfig
from .tpm import TPM


def check_compatible(cfg: MDPConfig, tpm: TPM, cfg_source: str = "the MDP config", tpm_source: str = "the TPM") -> None:
    """An LKV MDP needs the LKV's TPM (a model of the LCV), and vice versa, built for the MDP's step
    (``cfg_source`` and ``tpm_source`` name the files in the message)."""
    if cfg.role != tpm.role:
        raise ConfigError(
            f"{tpm_source} is the {tpm.role.upper()}'s model (role {tpm.role!r}) but {cfg_source} is an MDP of role "
            f"{cfg.role!r}; an {cfg.role.upper()} MDP needs a TPM built with --role {cfg.role}"
        )
    step = tpm.provenance.get("step_s")
    if step is not None and abs(float(step) - cfg.dt) > 1e-9:
        raise ConfigError(
            f"{cfg_source}: field 'dt' is {cfg.dt:g} s, but {tpm_source} was built for a step of {float(step):g} s "
            f"(its provenance 'step_s'): the opponent model must be of the MDP's step; build the TPM with "
            f"--step {cfg.dt:g} or set dt: {float(step):g}"
        )


#: bytes a state of the solver's arrays take (value, Q, gap, slack, two policies, five BiCGSTAB vectors,
#: stage cost and temporaries; measured with tracemalloc: 131-140 bytes a state with the transitions)
BYTES_PER_STATE = 128


def solver_bytes(cfg: MDPConfig, tpm: TPM) -> int:
    """An estimate of the memory a solve of ``cfg`` against ``tpm`` allocates."""
    nx, ny, nv, nvy, ni = cfg.shape
    n_out = tpm.out_ax.n * tpm.out_ay.n
    states = math.prod(cfg.shape)
    return (BYTES_PER_STATE * states + 32 * nx * ny * nv * n_out  # the opponent model on the grid, its support
            + 16 * nv * cfg.ax.n * tpm.out_ax.n + 16 * (nvy + ni) * cfg.ax.n * cfg.ay.n + 8 * nx * ny * ni)


def check_memory(cfg: MDPConfig, tpm: TPM, cfg_source: str = "the MDP config") -> None:
    """Refuse a solve whose arrays would exceed the memory budget (:mod:`policy_tools.checks`)."""
    require_memory(solver_bytes(cfg, tpm), f"{cfg_source}: a solve of its grid {' x '.join(map(str, cfg.shape))} "
                                           f"({math.prod(cfg.shape):,} states)")
