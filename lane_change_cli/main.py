"""``policy-tools``: build TPMs from driving data, solve the interaction MDPs, inspect the files."""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from policy_tools.version import __version__
from policy_tools.checks import check_out_file
from policy_tools.data.interactions import ExtractSettings
from policy_tools.data.tracks import DataError
from policy_tools.grid import Axis
from policy_tools.mdp import ConfigError, MDPConfig, SolveError
from policy_tools.execution import SCHEDULER_HELP, SchedulerError
from policy_tools.npzfile import ModelFileError
from policy_tools.tpm import DEFAULT_COND_AXES, DEFAULT_OUT_AX, DEFAULT_OUT_AY, TPM, Smoothing, check_size
from policy_tools.values import COUNT, Range, ValueCheckError, number, option, option_list, unique
from sim_bridge.core.peers import PeerUnavailable

from . import evaluation as ev
from . import scenes as scene_options
from .common import sources_of

#: the ranges of the options (documented in each --help)
FOLDS = Range(2, 1000, integer=True)
WORKERS = Range(1, 1024, integer=True)
PSEUDO_COUNTS = Range(0.0, 1e12)


def _axis_arg(name: str):
    def parse(text: str) -> Axis:
        try:
            lo, hi, n = text.split(",")
            return Axis.from_spec(name, [number(lo, "LO"), number(hi, "HI"), number(n, "N", COUNT)])
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"expected LO,HI,N for {name}, got {text!r} ({exc})") from None
    return parse


def _tpm_axes(a: argparse.Namespace) -> tuple[tuple[Axis, Axis, Axis], Axis, Axis]:
    """The TPM axes of the options (the a_Y outcomes only for the lkv role), checked against the memory budget."""
    out_ay = a.ay if a.role == "lkv" else Axis("ay", 0.0, 0.0, 1)
    axes = ((a.x_rel, a.y_rel, a.vx_rel), a.ax, out_ay)
    check_size(*axes)
    return axes


def _cmd_build_tpm(a: argparse.Namespace) -> int:
    from policy_tools.defaults import build_tpm_from

    if not (a.ngsim or a.commonroad or a.bag):
        raise SystemExit("build-tpm: give at least one source (--ngsim FILE, --commonroad FILE_OR_DIR or --bag DIR)")
    check_out_file(a.out)
    cond, out_ax, out_ay = _tpm_axes(a)
    settings = ExtractSettings(smooth_window_s=a.smooth_window)
    sm = None if a.cv_folds is not None else Smoothing(kappa=a.kappa, kappa_nb=a.kappa_nb, sigma_bins=a.sigma_bins,
                                           uniform_prior=a.uniform_prior)
    tpm = build_tpm_from(a.role, a.ngsim, a.commonroad, a.step, settings, sm, cond, out_ax, out_ay,
                         bags=a.bag, cv_folds=a.cv_folds)
    tpm.save(a.out)
    p = tpm.provenance
    print(f"wrote {a.out}: {a.role} TPM from {p['interactions']} unique interactions, {p['samples']} samples, "
          f"{len(p['sources'])} files")
    for folder, c in p["interactions_by_folder"].items():
        print(f"  {folder}: {c['files']} files, {c['found']} interactions found, {c['duplicates']} duplicates")
    if "smoothing_cv" in p:
        print(f"  smoothing chosen by {a.cv_folds}-fold grouped cross-validation: {vars(tpm.smoothing)}")
    return 0


def _cmd_validate_tpm(a: argparse.Namespace) -> int:

    from policy_tools.data.interactions import tpm_samples
    from policy_tools.defaults import no_samples_message
    from policy_tools.sources import collect
    from policy_tools.validation import TpmAxes, cross_validate, plot_calibration

    for name, path in (("--json", a.json), ("--plot", a.plot)):
        if path:
            check_out_file(path, name)
    cond, out_ax, out_ay = _tpm_axes(a)
    ngsim, commonroad, exclude, root = sources_of(a)
    col = collect(ngsim, commonroad, ExtractSettings(), root, (), frozenset(exclude))
    per = [tpm_samples([it], a.role, a.step) for it in col.interactions]
    if not any(len(s) for s in per):
        raise DataError(no_samples_message(col, a.step))
    try:
        v = cross_validate(per, col.groups, TpmAxes(a.role, cond, out_ax, out_ay), a.folds, calibration=bool(a.plot))
    except ValueError as exc:
        raise DataError(f"validate-tpm: {exc}") from None
    print(f"{a.role.upper()} TPM: {v.n_interactions} unique interactions ({len(set(col.groups))} groups of files), "
          f"{v.n_samples} samples, {a.folds} grouped folds of {v.fold_sizes} interactions")
    for folder, c in col.per_folder().items():
        print(f"  {folder}: {c['files']} files, {c['found']} interactions found, {c['duplicates']} duplicates")
    print(v.table())
    if a.json:
        Path(a.json).write_text(json.dumps(v.to_dict(), indent=2))
        print(f"wrote {a.json}")
    if a.plot:
        plot_calibration(v, a.plot)
        print(f"wrote {a.plot}")
    return 0


def _cmd_solve(a: argparse.Namespace) -> int:
    from policy_tools.defaults import solve_to_policy
    from policy_tools.solve_checks import check_compatible, check_memory

    check_out_file(a.out)
    cfg = MDPConfig.load(a.config)
    if a.max_iter is not None:
        cfg.solver["max_iter"] = a.max_iter
    tpm = TPM.load(a.tpm)
    check_compatible(cfg, tpm, a.config, a.tpm)
    check_memory(cfg, tpm, a.config)
    pol = solve_to_policy(cfg, tpm, a.tpm, progress=not a.quiet)
    pol.save(a.out)
    rep = pol.meta["solver"]
    n_rows = rep["n_states"] // cfg.shape[-1]
    for it in rep["iterations"]:
        print(f"  iteration {it['iteration']:2d}: {it['policy_changes']:9d} policy changes "
              f"({100 * it['searched_rows'] / n_rows:.0f} % of the states searched), Bellman residual "
              f"{it['bellman_residual']:.3e}, evaluation {it['eval_iterations']} BiCGSTAB iterations "
              f"(residual {it['eval_residual']:.1e})")
    print(f"wrote {a.out}: {rep['n_states']:,} states, {rep['n_actions']} actions, converged {rep['converged']} "
          f"in {len(rep['iterations'])} iterations, {rep['wall_s']:.1f} s")
    return 0 if rep["converged"] else 3


def _cmd_inspect(a: argparse.Namespace) -> int:
    from policy_tools import inspect as ins
    from policy_tools.policy import Policy

    if a.plot:
        check_out_file(a.plot, "--plot")
    kind = ins.file_kind(a.file)
    names = ("X_REL", "Y_REL", "VX_REL", "VY_REL", "V_INT")
    if kind == "tpm":
        t = TPM.load(a.file)
        print(ins.describe_tpm(t))
        fixed = list(enumerate(t.cond_axes))
        if a.plot:
            ins.plot_tpm(t, a.plot, tuple(a.at[:3]))
    else:
        p = Policy.load(a.file)
        print(ins.describe_policy(p))
        fixed = [(i, p.cfg.state_axes[i]) for i in (1, 3, 4)]
        if a.plot:
            ins.plot_policy(p, a.plot, a.at[1], a.at[3], a.at[4])
    for i, ax in fixed:  # the slice is drawn at the grid's edge for a state outside it: say so
        if a.plot and not ax.lo <= a.at[i] <= ax.hi:
            edge = min(max(a.at[i], ax.lo), ax.hi)
            print(f"note: --at {names[i]}={a.at[i]:g} is outside the grid [{ax.lo:g}, {ax.hi:g}] of {a.file}: the "
                  f"slice is drawn at {names[i]}={edge:g}, the nearest edge", file=sys.stderr)
    if a.plot:
        print(f"wrote {a.plot}")
    return 0


def _cmd_defaults(a: argparse.Namespace) -> int:
    from policy_tools import defaults as d
    from sim_bridge.evaluation.human_reference import check_human_reference, write_human_reference

    data = Path(a.data) if a.data else d.data_dir()
    if a.write:
        for role in ("lkv", "lcv"):
            t = d.derive_default_tpm(role, data)
            t.save(d.tpm_path(role))
            print(f"wrote {d.tpm_path(role)} ({t.provenance['interactions']} interactions, {t.provenance['samples']} samples)")
        print(f"wrote {write_human_reference(data)}")
        return 0
    problems = d.check_defaults(data) + check_human_reference(data)
    for p in problems:
        print(p)
    print("shipped TPMs match the data" if not problems else "shipped TPMs DIFFER from the data")
    return 1 if problems else 0


def _prepare_items(items: list[str]) -> list[tuple[str, str]]:
    """ROLE[=POLICY] items -> (role, policy spec); each role once."""
    out: dict[str, str] = {}
    for item in items or ["lkv", "lcv"]:
        role, _, spec = item.partition("=")
        if role not in ("lkv", "lcv"):
            raise SystemExit(f"policy-tools prepare: {item!r}: expected lkv or lcv, optionally =POLICY (a .npz file, "
                             "a character or a zoo selector)")
        if role in out:
            raise SystemExit(f"policy-tools prepare: role {role} given twice ({role}={out[role]!r} and {item!r})")
        out[role] = spec
    return list(out.items())


def _cmd_prepare(a: argparse.Namespace) -> int:
    from policy_tools.cache import writable
    from policy_tools.policies import resolve_policy, unsolved_policy

    for role, spec in _prepare_items(a.items):
        what = f"the {role.upper()} policy" + (f" {spec!r}" if spec else " (default)")
        pending = unsolved_policy(role, spec)
        if pending is not None:
            writable(pending.parent)
            print(f"policy-tools prepare: {what} is not solved yet (first use): solving it now into {pending.parent} "
                  "(about 10-30 s on 2 cores, once)", file=sys.stderr, flush=True)
        path = resolve_policy(role, spec, progress=not a.quiet)
        if pending is None and spec:  # a file or a zoo's: usable by this role's driver? (a driver checks it again)
            from policy_tools.policy import load_policy  # numba (0.5 s): not for the default policies

            policy = load_policy(path)
            if policy.role != role:
                raise ValueError(f"{role}={spec}: {path} is an {policy.role.upper()} policy, but it is given for the "
                                 f"{role.upper()}")
        print(f"{role.upper()}: {path}" + (" (solved now)" if pending is not None else " (ready)"))
    return 0


def _cmd_evaluate(a: argparse.Namespace) -> int:
    from .evaluation import run_evaluate

    return run_evaluate(a)


def _weights(text: str) -> dict[str, float]:
    """--weights name=value,...: every name a weight of the MDPs, each once, every value finite."""
    from policy_tools.mdp import LCV_WEIGHTS, LKV_WEIGHTS

    items = [t.strip() for t in text.split(",") if t.strip()]
    names = [t.partition("=")[0].strip() for t in items]
    try:
        unique(names, "--weights", LKV_WEIGHTS + LCV_WEIGHTS)
    except ValueCheckError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--weights: ")) from None
    out = {}
    for item, name in zip(items, names):
        _, eq, value = item.partition("=")
        if not eq:
            raise argparse.ArgumentTypeError(f"{item!r}: expected name=value")
        try:
            out[name] = number(value, name)
        except ValueCheckError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    return out


def _cmd_sweep(a: argparse.Namespace) -> int:
    from policy_tools.checks import check_out_folder
    from policy_tools.execution import check_scheduler
    from policy_tools.zoo import is_zoo_folder, sweep

    check_scheduler(a.scheduler)
    check_out_folder(a.out, resumable=is_zoo_folder)
    chars = {"lkv": a.alpha_agg or [], "lcv": a.beta_agg or []}
    entries = sweep(a.role, chars, a.weights or {}, a.out, a.scheduler, a.workers, progress=not a.quiet,
                    configs={"lkv": a.lkv_config, "lcv": a.lcv_config})
    print(f"{a.out}/index.json: {len(entries)} policies")
    for e in entries:
        agg = "alpha_agg" if e["role"] == "lkv" else "beta_agg"
        print(f"  {e['file']}: {e['role'].upper()} {agg}={e['weights'][agg]:g}, converged {e['converged']} in "
              f"{e['iterations']} iterations ({e['wall_s']:.1f} s); select it with sdp:{a.out}@{agg}={e['weights'][agg]:g}")
    return 0


def _cmd_replay(a: argparse.Namespace) -> int:
    from .evaluation import run_replay

    return run_replay(a)


def _cmd_calibrate(a: argparse.Namespace) -> int:
    from .evaluation import run_calibrate

    return run_calibrate(a)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="policy-tools", description=__doc__)
    p.add_argument("--version", action="version", version=f"policy-tools {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="log every file read and every skipped row")
    p.add_argument("--debug", action="store_true", help="show the Python traceback of an error")
    sub = p.add_subparsers(dest="command", required=True)

    def sources(q: argparse.ArgumentParser, bags: bool = True, default: str = "") -> None:
        q.add_argument("--ngsim", nargs="+", default=[], metavar="FILE",
                       help="NGSIM trajectory files (raw .txt, 18-column CSV or the 25-column data.transportation.gov export)")
        q.add_argument("--commonroad", nargs="+", default=[], metavar="FILE_OR_DIR",
                       help="CommonRoad scenario XML files (2017a, 2018a, 2018b, 2020a) or folders of them (searched "
                            "recursively)" + default)
        if bags:
            q.add_argument("--bag", nargs="+", default=[], metavar="DIR",
                           help="bags recorded by this simulator's mcap_recorder (e.g. human-driven runs)")

    def tpm_axes(q: argparse.ArgumentParser) -> None:
        q.add_argument("--step", type=option(Range(0.0, 10.0, lo_open=True)), default=0.5,
                       help="time step of the MDP the TPM is for, s, in (0, 10] (default 0.5)")
        q.add_argument("--x-rel", type=_axis_arg("x_rel"), default=DEFAULT_COND_AXES[0], metavar="LO,HI,N",
                       help="X_rel bin centres, m (default -30,50,17; a negative LO needs --x-rel=LO,HI,N)")
        q.add_argument("--y-rel", type=_axis_arg("y_rel"), default=DEFAULT_COND_AXES[1], metavar="LO,HI,N",
                       help="Y_rel bin centres, m (default -0.5,4.5,6)")
        q.add_argument("--vx-rel", type=_axis_arg("vx_rel"), default=DEFAULT_COND_AXES[2], metavar="LO,HI,N",
                       help="vX_rel bin centres, m/s (default -5,5,11)")
        q.add_argument("--ax", type=_axis_arg("ax"), default=DEFAULT_OUT_AX, metavar="LO,HI,N",
                       help="opponent a_X outcomes, m/s^2 (default -4,4,9)")
        q.add_argument("--ay", type=_axis_arg("ay"), default=DEFAULT_OUT_AY, metavar="LO,HI,N",
                       help="opponent a_Y outcomes for the lkv role, m/s^2 (default -1.5,1.5,5)")

    b = sub.add_parser("build-tpm", help="build a transition probability model (eq. 1) from driving data",
                       description="Extract confirmed lane changes with their target-lane follower from driving "
                                   "data and count the opponent's accelerations into a TPM file.")
    b.add_argument("--role", choices=("lkv", "lcv"), required=True,
                   help="whose model: lkv = the LKV's model of the LCV's (a_X, a_Y); lcv = the LCV's model of the LKV's a_X")
    sources(b)
    b.add_argument("--out", required=True, help="TPM file to write (.npz)")
    tpm_axes(b)
    b.add_argument("--kappa", type=option(PSEUDO_COUNTS), default=Smoothing.kappa,
                   help="pseudo-counts pulling a bin to its neighbourhood, in [0, 1e12]")
    b.add_argument("--kappa-nb", type=option(PSEUDO_COUNTS), default=Smoothing.kappa_nb,
                   help="pseudo-counts pulling a neighbourhood to the pooled data, in [0, 1e12]")
    b.add_argument("--sigma-bins", type=option(Range(0.0, 100.0)), default=Smoothing.sigma_bins,
                   help="neighbourhood Gaussian width, in bins, in [0, 100] (0: the bin alone)")
    b.add_argument("--uniform-prior", type=option(Range(0.0, 1e12)), default=Smoothing.uniform_prior,
                   help="pseudo-counts spread over all outcomes, in [0, 1e12] (0: never-seen accelerations keep "
                        "probability 0)")
    b.add_argument("--cv-folds", type=option(FOLDS), default=None, metavar="K",
                   help="choose the smoothing by grouped K-fold cross-validation (K >= 2, as the shipped TPMs) instead "
                        "of the --kappa ... options")
    b.add_argument("--smooth-window", type=option(Range(0.0, 30.0, lo_open=True)),
                   default=ExtractSettings.smooth_window_s,
                   help="Savitzky-Golay window for speeds and accelerations, s, in (0, 30] (default 1.5)")
    b.set_defaults(func=_cmd_build_tpm)

    v = sub.add_parser("validate-tpm", help="held-out (grouped K-fold) log-likelihood of TPMs against baselines",
                       description="Grouped K-fold cross-validation of the opponent models: files that share traffic "
                                   "stay in one fold; the held-out log-likelihood of the opponent's next action for "
                                   "the pooled marginal, the unsmoothed frequencies, the previous smoothing and every "
                                   "smoothing of a grid (the best is the one the shipped TPMs use).")
    v.add_argument("--role", choices=("lkv", "lcv"), required=True, help="whose model (see build-tpm)")
    sources(v, bags=False, default="; default: the shipped TPMs' sources in $LANE_CHANGE_DATA or ../shared/data")
    v.add_argument("--folds", type=option(FOLDS), default=5, help="number of grouped folds, >= 2 (default 5)")
    v.add_argument("--plot", metavar="PNG", help="write a calibration figure (predicted vs observed probability)")
    v.add_argument("--json", metavar="FILE", help="write every score as JSON")
    tpm_axes(v)
    v.set_defaults(func=_cmd_validate_tpm)

    s = sub.add_parser("solve", help="solve an interaction MDP by policy iteration (eq. 8-9, 13-14)",
                       description="Solve the LKV or LCV MDP against its TPM and write the policy table.")
    s.add_argument("--config", required=True, help="MDP configuration (YAML: role, dt, gamma, grid, actions, weights)")
    s.add_argument("--tpm", required=True, help="TPM file of the same role")
    s.add_argument("--out", required=True, help="policy file to write (.npz)")
    s.add_argument("--max-iter", type=option(Range(1, 100_000, integer=True)), default=None,
                   help="policy-iteration limit, >= 1 (default: the config's, else 50)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_solve)

    i = sub.add_parser("inspect", help="print a TPM's or policy's settings and summary, optionally plot a slice")
    i.add_argument("file", help="TPM or policy file")
    i.add_argument("--plot", metavar="PNG", help="write a plot: a TPM's distribution (like the paper's Fig. 4) "
                                                 "or a policy over X_rel x vX_rel")
    i.add_argument("--at", type=option(Range()), nargs=5, default=[6.0, 2.5, 0.0, 0.0, 0.0],
                   metavar=("X_REL", "Y_REL", "VX_REL", "VY_REL", "V_INT"),
                   help="state of the slice: a TPM uses the first three, a policy fixes Y_REL, VY_REL and V_INT "
                        "(default 6 2.5 0 0 0, the paper's Fig. 4 state)")
    i.set_defaults(func=_cmd_inspect)

    d = sub.add_parser("defaults", help="check (or rewrite) the shipped TPMs against the real data",
                       description="Re-derive the shipped default TPMs from the NGSIM data and compare them exactly.")
    d.add_argument("--data", help="data folder (default: $LANE_CHANGE_DATA or ../shared/data)")
    d.add_argument("--write", action="store_true", help="rewrite the shipped TPMs instead of checking them")
    d.set_defaults(func=_cmd_defaults)

    q = sub.add_parser("prepare", help="solve the default policies (or the ones named) into the cache, once",
                       description="Make sure every SDP policy a run needs is solved: the default characters are "
                                   "solved on first use and cached ($LANE_CHANGE_CACHE, else ~/.cache/lane_change_sim); "
                                   "files and zoo selectors are checked.  run_scenario.sh calls this before a run "
                                   "starts, so no node has to solve while the clock waits.")
    q.add_argument("items", nargs="*", metavar="ROLE[=POLICY]",
                   help="lkv or lcv, with a policy as the drivers take it: a .npz file, a character (aggressive, "
                        "conservative, calibrated) or ZOO@key=value (default: lkv lcv, the default characters)")
    q.add_argument("--quiet", action="store_true", help="no progress bar")
    q.set_defaults(func=_cmd_prepare)

    w = sub.add_parser("sweep", help="the policy zoo: solve every driver character once (resumable, parallel, Dask)",
                       description="Solve the default MDP of each role for every value of its character weight; each "
                                   "policy is named by the hash of its MDP and TPM, so finished ones are never solved "
                                   "again; ZOO/index.json lists them.  Select one with sdp:ZOO@alpha_agg=0.01.")
    w.add_argument("--role", type=option_list(known=("lkv", "lcv")), default=["lkv", "lcv"],
                   help="comma-separated roles (default lkv,lcv)")
    w.add_argument("--alpha-agg", type=option_list(Range()), default=None,
                   help="LKV character weights, e.g. --alpha-agg=-0.02,-0.01,0,0.01,0.02 (each once)")
    w.add_argument("--beta-agg", type=option_list(Range()), default=None,
                   help="LCV character weights, e.g. --beta-agg=-0.02,-0.01,0,0.01,0.02 (each once)")
    w.add_argument("--weights", type=_weights, default=None,
                   help="other weights for every policy, e.g. alpha_comf=0.1,beta_comf_x=0.1 (names of the MDPs' weights)")
    w.add_argument("--out", type=Path, required=True,
                   help="the zoo folder: new, empty, or a zoo of an earlier sweep (resumed)")
    w.add_argument("--lkv-config", type=Path, help="the LKV's base MDP configuration (default: the shipped lkv.yaml)")
    w.add_argument("--lcv-config", type=Path, help="the LCV's base MDP configuration (default: the shipped lcv.yaml)")
    w.add_argument("--scheduler", default=None, help=SCHEDULER_HELP)
    w.add_argument("--workers", type=option(WORKERS), default=None,
                   help="processes of the local pool or LocalCluster, >= 1 (default: 2)")
    w.add_argument("--quiet", action="store_true", help="no progress bar")
    w.set_defaults(func=_cmd_sweep)

    sc = sub.add_parser("scenes", help="list the real lane changes as scenes (with --why-dropped: every crossing and why)")
    scene_options.add_scenes_arguments(sc)
    sc.set_defaults(func=scene_options.cmd_scenes)
    e = sub.add_parser("evaluate", help="Monte Carlo evaluation of decision-maker pairs (the paper's Table III)")
    r = sub.add_parser("replay", help="replay real interactions with a model driving one vehicle, against the human")
    c = sub.add_parser("calibrate", help="choose the SDP safety and comfort weights on real drivers (held-out folds)")
    ev.add_arguments(e)
    ev.add_replay_arguments(r)
    ev.add_calibrate_arguments(c)
    e.set_defaults(func=_cmd_evaluate)
    r.set_defaults(func=_cmd_replay)
    c.set_defaults(func=_cmd_calibrate)
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(message)s")
    try:
        return int(args.func(args) or 0)
    except (DataError, ConfigError, ModelFileError, FileNotFoundError, SchedulerError, ValueError, OSError,
            SolveError, PeerUnavailable) as exc:
        if args.debug:
            raise
        print(f"policy-tools {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
