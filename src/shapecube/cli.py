"""The ``shapecube`` command line: run, status, report, compare, catalogue."""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from pathlib import Path

#: name -> (galaxies, chunk, walkers, burn, steps)
PRESETS = {
    "quick": {"galaxies": 256, "chunk": 32, "walkers": 50, "burn": 300, "steps": 200},
    "paper": {"galaxies": 1_048_576, "chunk": 256, "walkers": 50, "burn": 300, "steps": 200},
}


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _nonneg_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {value}")
    return value


def _scheduler(text: str) -> str:
    from shapecube.errors import ConfigError
    from shapecube.store.runner import validate_scheduler

    try:
        return validate_scheduler(text)
    except ConfigError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


class _Renamed(argparse.Action):
    """An option that was renamed: refused with a message naming its new name."""

    def __init__(self, option_strings, dest, new, **kwargs):
        self.new = new
        super().__init__(option_strings, dest, nargs="?", default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        parser.error(f"{option_string} is the master seed of `shapecube run` only; the seed of the bootstrap is "
                     f"{self.new}")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="shapecube",
        description="LSST-like x Euclid-like galaxy shape measurement synergies (Schuhmann, Heymans & Zuntz 2019): "
        "simulate, fit four ways, calibrate, report.",
    )
    sub = ap.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="simulate and fit galaxies into a Zarr store (resumes an interrupted run)",
                         description="Simulate galaxies (GalSim) and fit them four ways into a Zarr store. Started "
                         "again with the same arguments, it finishes the missing chunks only.")
    run.add_argument("--preset", choices=sorted(PRESETS), default="quick",
                     help=f"quick: {PRESETS['quick']['galaxies']} galaxies in chunks of {PRESETS['quick']['chunk']} "
                     "at the paper's chain settings (minutes on 2 cores); paper: 1,048,576 galaxies in chunks of "
                     f"{PRESETS['paper']['chunk']}, 50 walkers x (300 + 200) steps (default: %(default)s)")
    run.add_argument("--store", type=Path, metavar="PATH",
                     help="Zarr store path (default: store/PRESET.zarr, i.e. store/quick.zarr or store/paper.zarr)")
    run.add_argument("--galaxies", type=_positive_int, metavar="N",
                     help="number of galaxies (default: the preset's, quick 256, paper 1,048,576)")
    run.add_argument("--seed", type=_nonneg_int, default=1, help="master seed of the run (default: %(default)s)")
    run.add_argument("--chunk", type=_positive_int, metavar="GALAXIES",
                     help="galaxies per chunk, the unit of work and of resumption (default: the preset's, "
                     "quick 32, paper 256)")
    run.add_argument("--walkers", type=_positive_int, help="MCMC walkers (default: the preset's, 50 as in the paper)")
    run.add_argument("--burn", type=_nonneg_int, metavar="STEPS",
                     help="burn-in steps per walker (default: the preset's, 300 as in the paper)")
    run.add_argument("--steps", type=_positive_int, help="sampling steps per walker after the burn-in (default: the "
                     "preset's, 200 as in the paper)")
    run.add_argument("--sampler", choices=["emcee", "stretch", "stretch-da"],
                     help="MCMC sampler: emcee's EnsembleSampler (the paper's; default: fit.sampler, emcee), "
                     "shapecube's numba implementation of the same stretch move (statistically equivalent, not "
                     "bit-equal), or that move with delayed acceptance (same posterior, ~60%% of the likelihood "
                     "evaluations)")
    run.add_argument("--config", type=Path, metavar="FILE.toml",
                     help="settings from a TOML file with tables [lsst] [euclid] [sim] [fit] (keys as for --set; "
                     "default: none)")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="settings",
                     help="one setting, repeatable (default: none): lsst.<field> / euclid.<field> (every Survey "
                     "field, e.g. lsst.psf_width_is=sigma, euclid.depth_definition=s2n_w), sim.<SimConfig field>, "
                     "fit.<FitConfig field>; `shapecube run --list-keys` lists every key with its type, default "
                     "and unit. Precedence: defaults < --preset < --config < flags such as --walkers < --set")
    run.add_argument("--list-keys", action="store_true",
                     help="print every key --set and --config accept, with its type, default and unit, and exit")
    run.add_argument("--print-config", action="store_true",
                     help="print the effective configuration as TOML (usable as --config) and exit")
    run.add_argument("--scheduler", default="local", type=_scheduler,
                     help="'local' (a LocalCluster of one single-threaded worker process per core), 'threads', "
                     "'synchronous', or the address of a running dask scheduler (tcp://host:8786) "
                     "(default: %(default)s)")
    run.add_argument("--workers", type=_positive_int, metavar="PROCESSES",
                     help="worker processes of the local cluster (default: one per core)")
    run.add_argument("--dashboard", nargs="?", const=":8787", metavar="ADDRESS",
                     help="serve dask's dashboard and print its link, with --scheduler local or an address "
                     "(default: no dashboard; --dashboard alone: port 8787, or a free port if that is taken)")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.add_argument("--verify", action="store_true",
                     help="before resuming, rebuild unreadable variable metadata from the run's definition, check "
                     "every variable of every finished chunk (checksums, presence, finite values) and recompute "
                     "exactly the damaged chunks")
    run.add_argument("--allow-mixed-builds", action="store_true",
                     help="proceed where the workers run different builds (CPU model, vector width, numba/llvmlite "
                     "versions), or another build than the store's finished chunks, whose results differ in the "
                     "last bits; each chunk's build stays recorded and `shapecube status` shows the mix (default: "
                     "refused, naming the builds)")

    status = sub.add_parser("status", help="progress of a store: chunks done, rate, time left",
                            description="Chunks done / total, galaxies per hour so far and the estimated time left.")
    status.add_argument("path", type=Path, help="the run's Zarr store")
    status.add_argument("--verify", action="store_true",
                        help="check every variable of every finished chunk (checksum, presence, finite values where "
                        "the fit is good) and list each damaged chunk by variable and galaxy range (exit 4)")

    report = sub.add_parser("report", help="the paper's figures and the headline table from a store",
                            description="Write fig1..fig6 (PNG) and report.md (summary table) for a finished store.")
    report.add_argument("path", type=Path, help="the run's Zarr store")
    report.add_argument("--out", type=Path, metavar="DIR",
                        help="output folder (default: PATH without .zarr + '_report')")
    report.add_argument("--precision-grid", nargs=2, type=_positive_int, metavar=("NMAG", "NSIZE"),
                        help="precision grid size (paper: 30 12; default: the grid policy's, the paper's on a cube that fills it, else coarser)")
    report.add_argument("--gelman-rubin", nargs=2, type=_positive_int, metavar=("GALAXIES", "REPEATS"),
                        help="also refit the first GALAXIES galaxies REPEATS times from different walker starts "
                        "(the run's chain settings) and report Gelman-Rubin R (paper: 1024 x 32; default: no refits)")
    report.add_argument("--isolated", type=Path, metavar="STORE",
                        help="a blended store only: the store of the same galaxies fitted in isolation (same seed, "
                        "galaxy count and catalogue, sim.scene = isolated), for the error inflation per separation (default: "
                        "none, the blended store's own precision only)")
    report.add_argument("--partial", action="store_true",
                        help="report on the finished galaxies of an unfinished store (refused otherwise); the report "
                        "says so in its first line and its table")
    _bootstrap_args(report)

    compare = sub.add_parser("compare", help="headline tables of several stores side by side, with errors",
                             description="The headline numbers of several stores side by side (one column per "
                             "store, labelled by the settings that differ), each with a bootstrap error over "
                             "galaxies; Figure 6 of all stores overlaid and Figure 3 side by side (PNG). Writes "
                             "compare.md, compare.csv, compare_fig6.png, compare_fig3.png into --out.")
    compare.add_argument("stores", nargs="+", type=Path, metavar="STORE")
    compare.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder (required)")
    compare.add_argument("--precision-grid", nargs=2, type=_positive_int, metavar=("NMAG", "NSIZE"),
                         help="precision grid, the same for every store (default: as report chooses it for "
                         "the smallest store)")
    _bootstrap_args(compare)

    catalogue = sub.add_parser("catalogue", help="a store's catalogue: everything but the pixels (a few %% of its size)",
                               description="Write the catalogue of a store: every variable except the pixels "
                               "(stamps, weights, PSF images) in a store of its own, which status, report, "
                               "compare and open_cube read like the store. The source's finished chunks are "
                               "verified first; pending galaxies stay pending; a run cannot resume into a "
                               "catalogue (docs/store.md#catalogues).")
    catalogue.add_argument("path", type=Path, help="the run's Zarr store")
    catalogue.add_argument("--out", type=Path, required=True, metavar="PATH",
                           help="the catalogue's path, a new Zarr store (required; never overwritten)")
    catalogue.add_argument("--float32", action="store_true",
                           help="round floating-point variables (not the bookkeeping) to float32, relative 6e-8: "
                           "about half the bytes (default: the store's values, bit for bit)")
    return ap


def _bootstrap_args(parser):
    parser.add_argument("--bootstrap", type=_positive_int, default=100, metavar="N",
                        help="bootstrap resamplings of the galaxies for the errors of the headline numbers "
                        "(default: %(default)s resamplings; each costs about one precision calibration)")
    parser.add_argument("--bootstrap-seed", type=_nonneg_int, default=0, metavar="SEED",
                        help="seed of the bootstrap resamplings (default: %(default)s)")
    parser.add_argument("--seed", action=_Renamed, new="--bootstrap-seed", help=argparse.SUPPRESS)
    parser.add_argument("--residuals", choices=["observed", "calibrated"], default="observed",
                        help="unit of the robust delta_e: 'observed' = std(eta) of the bias model (default) or "
                        "'calibrated' = the paper's literal true minus calibrated shear, std(eta)/|1+m|")


def _run_config(args):
    """(galaxies, chunk, SimConfig, FitConfig) of ``shapecube run``: defaults < preset <
    --config < explicit flags < --set (``shapecube.settings``)."""
    from shapecube import settings as config

    preset = PRESETS[args.preset]
    layers = [{"fit.nwalkers": preset["walkers"], "fit.nburn": preset["burn"], "fit.nsteps": preset["steps"]}]
    if args.config is not None:
        layers.append(config.load_toml(args.config))
    flags = {"fit.nwalkers": args.walkers, "fit.nburn": args.burn, "fit.nsteps": args.steps,
             "fit.sampler": args.sampler}
    layers.append({k: v for k, v in flags.items() if v is not None})
    layers.append(config.parse_set(args.settings))
    sim, fit = config.resolve(*layers)
    galaxies = args.galaxies or preset["galaxies"]
    return galaxies, min(args.chunk or preset["chunk"], galaxies), sim, fit


def cmd_run(args) -> int:
    import shapecube as sc
    from shapecube.report.run_summary import quick_summary
    from shapecube.sim.stamps import CLIENT_BYTES_PER_GALAXY
    from shapecube.store.group import open_cube, store_status
    from shapecube.store.preflight import estimate_store_bytes, image_pixels, preflight
    from shapecube.store.write import to_store

    if args.list_keys:
        from shapecube.settings import describe_keys

        print(describe_keys(), end="")
        return 0
    if args.store is None:  # the default follows the preset
        args.store = Path(f"store/{args.preset}.zarr")
    if args.dashboard is not None and args.scheduler in ("threads", "synchronous"):
        from shapecube.errors import ConfigError

        raise ConfigError(f"--dashboard needs a dask cluster: --scheduler local or a scheduler address, not "
                          f"{args.scheduler!r}")
    galaxies, chunk, sim, fit = _run_config(args)
    if args.print_config:
        from shapecube.settings import to_toml

        print(to_toml(sim, fit, header=f"shapecube {sc.__version__}: effective configuration of `shapecube run`\n"
                      f"(run-level, command line only: --galaxies {galaxies} --chunk {chunk} --seed {args.seed} "
                      f"--store {args.store})"),
              end="")
        return 0
    cube = sc.simulate(n_galaxies=galaxies, seed=args.seed, chunk=chunk, config=sim)  # refuses what memory cannot hold
    cube = cube.shapecube.fit(config=fit)
    disk = estimate_store_bytes(image_pixels(cube), galaxies)
    print(f"shapecube run: {galaxies:,} galaxies in chunks of {chunk}, "
          f"{fit.nwalkers} walkers x ({fit.nburn} + {fit.nsteps}) steps, seed {args.seed} -> {args.store}\n"
          f"estimate: at most {disk / galaxies / 1024:.0f} KiB per galaxy on disk uncompressed "
          f"({disk / 2**30:,.2f} GiB in all; about a quarter of that after compression), "
          f"{CLIENT_BYTES_PER_GALAXY * galaxies / 2**20:,.1f} MiB of memory here", flush=True)
    with contextlib.ExitStack() as stack:
        scheduler = args.scheduler
        if args.dashboard is not None:  # a cluster of our own (or the given scheduler's client), to show its link
            from shapecube.store.runner import connect, local_cluster

            scheduler = stack.enter_context(local_cluster(args.workers, dashboard_address=args.dashboard)
                                            if scheduler == "local" else connect(scheduler))
            print(f"dashboard: {scheduler.dashboard_link}", flush=True)
        # the one pre-flight: another run's store, a live writer or an unreachable cluster is refused before any work
        plan = preflight(cube, args.store, scheduler, allow_mixed_builds=args.allow_mixed_builds)
        if plan.state == "resume":
            print(f"resuming: {plan.chunks_done}/{plan.chunks_total} chunks already done"
                  if plan.chunks_total is not None
                  else "resuming: the store's progress is unreadable (damaged metadata: --verify rebuilds it)",
                  flush=True)
        t0 = time.time()
        to_store(cube, args.store, scheduler=scheduler, progress=not args.no_progress, verify=args.verify,
                 workers=args.workers, plan=plan, allow_mixed_builds=args.allow_mixed_builds)
    st = store_status(args.store)
    print(f"done: {st['chunks_done']}/{st['chunks_total']} chunks, {st['galaxies_done']} galaxies, "
          f"{time.time() - t0:.1f} s this session")
    print(quick_summary(open_cube(args.store)))
    return 0


def cmd_status(args) -> int:
    from shapecube.store.group import store_status
    from shapecube.store.verify import damaged_chunks, verify_store

    st = store_status(args.path)
    if args.verify:
        damage = verify_store(args.path)
        if damage:
            ranges = damaged_chunks(damage)
            coords = sorted({d.variable for d in damage if d.coordinate})
            what = [f"{len(ranges)} finished chunk(s) damaged ({len(damage) - len(coords)} variable chunk(s))"] * bool(ranges)
            what += [f"coordinate(s) {', '.join(coords)} damaged"] * bool(coords)
            print(f"{args.path}: {'; '.join(what)}:")
            for d in damage[:50]:
                print(f"  {d}")
            if len(damage) > 50:
                print(f"  ... and {len(damage) - 50} more")
            todo = ["rebuilds the coordinates from the run's definition"] * bool(coords)
            todo += ["recomputes exactly these chunks"] * bool(ranges)
            print(f"`shapecube run --verify` with the run's arguments {' and '.join(todo)}")
            return 4
        print(f"{args.path}: every variable of every finished chunk verified (checksums, presence, finite values)")
    print(f"{st['path']}: {st['chunks_done']}/{st['chunks_total']} chunks done "
          f"({st['galaxies_done']}/{st['galaxies_total']} galaxies, chunk {st['chunk']})")
    _print_builds(st)
    rate = st.get("galaxies_per_hour")
    if rate:
        left = (st["galaxies_total"] - st["galaxies_done"]) / rate
        print(f"rate so far: {rate:,.0f} galaxies/hour; estimated time left: {left:.2f} h")
    else:
        print("rate so far: not yet measured (no chunk timed)")
    return 0 if st["chunks_done"] == st["chunks_total"] else 3


def _print_builds(st):
    """The builds of the finished chunks (docs/store.md): one line per build, this machine's marked."""
    from shapecube.simd import build_fingerprint, build_hex, build_id, describe_build

    builds = st.get("builds")
    if builds is None:
        print("builds: not recorded (a store written before shapecube recorded each chunk's build)")
        return
    if not builds:
        return
    here = build_id(build_fingerprint())
    total = sum(len(r) for r in builds.values())
    lines = []
    for bid, ranges in sorted(builds.items(), key=lambda kv: -len(kv[1])):
        count = f"all {total} chunks" if len(builds) == 1 else f"{len(ranges)} of {total} chunks"
        mine = ", this machine's build" if bid == here else ""
        if bid == 0:
            lines.append(f"no build recorded ({count})")
        else:
            lines.append(f"build {build_hex(bid)}: {describe_build(st['build_fingerprints'].get(bid))} "
                         f"({count}{mine})")
    if len(lines) == 1:
        print(f"computed with {lines[0]}")
    else:
        print(f"computed with {len(lines)} builds (mixed: their results differ in the last bits):")
        for line in lines:
            print(f"  {line}")


def cmd_report(args) -> int:
    from shapecube.analysis.pending import PARTIAL_ATTR, finished_only
    from shapecube.errors import ConfigError, StoreError
    from shapecube.report.markdown import write_report
    from shapecube.store.group import open_cube, store_status
    from shapecube.store.verify import verify_store

    out = args.out or args.path.with_name(args.path.stem + "_report")
    cube = open_cube(args.path)
    cube = finished_only(cube, args.partial, str(args.path), option="--partial")
    used = ["mag", "size", "e_true", "g_true", "e", "e_err", "s2n", "fit_flags", "T", "F", "status"]
    damage = verify_store(args.path, variables=used)
    if damage:
        raise StoreError(f"{args.path}: {len(damage)} chunk(s) of the variables the report reads are damaged "
                         f"(first: {damage[0]}); `shapecube status --verify` lists them and `shapecube run --verify` "
                         "recomputes them")
    if PARTIAL_ATTR in cube.attrs:
        print(cube.attrs[PARTIAL_ATTR])
    choice, cal, cal_acc = _grids_for(cube, args.precision_grid, residuals=args.residuals)
    if args.precision_grid and not choice.available("precision"):
        raise ConfigError(f"--precision-grid {' '.join(map(str, args.precision_grid))}: {choice.note}; ask for a "
                          "smaller grid")
    if choice.note:
        print(f"note: {choice.note}")
    gr = None
    if args.gelman_rubin:
        from shapecube.analysis.convergence import gelman_rubin
        from shapecube.fit.config import FitConfig
        from shapecube.schema import decode_setting

        config = FitConfig.from_dict(decode_setting(cube.attrs, "fit_config", str(args.path)))
        galaxies, repeats = args.gelman_rubin
        print(f"Gelman-Rubin: {galaxies} galaxies x {repeats} repeats ...", flush=True)
        gr = gelman_rubin(cube, galaxies=galaxies, repeats=repeats, config=config)
    errors = None
    if cal is not None:
        from shapecube.analysis.headline import bootstrap, edges_of

        print(f"bootstrap: {args.bootstrap} resamplings of the galaxies for the errors ...", flush=True)
        errors = bootstrap(cube, edges=edges_of(cal), n_resamples=args.bootstrap, seed=args.bootstrap_seed,
                           residuals=args.residuals)
    reference = None
    if args.isolated:
        if "scene" not in cube.variables:
            raise ConfigError(f"--isolated: {args.path} is not a blended store (sim.scene = 'isolated'); the option "
                              "pairs a pairs or field store with its isolated twin")
        reference = open_cube(args.isolated)
    path = write_report(cube, out, cal=cal, cal_acc=cal_acc, gr=gr, errors=errors, grids=choice, reference=reference)
    st = store_status(args.path)
    secs = st["compute_seconds"]
    with open(path, "a") as fh:
        fh.write("\n## Cost\n\n")
        fh.write(f"{st['galaxies_done']:,} of {st['galaxies_total']:,} galaxies done; compute {secs / 3600:.2f} "
                 f"core-hours ({secs / max(st['galaxies_done'], 1):.3f} core-seconds per galaxy: simulation, three "
                 "fits, catalogue combination and writing)\n")
    print(f"wrote {path}")
    return 0


def _grids_for(cube, precision_grid=None, residuals="observed"):
    """``(choice, cal, cal_acc)``: the grid policy's choice for the cube
    (``shapecube.analysis.grids.grid_policy``) and the precision and accuracy (robust weights)
    calibrations on its grids; None for a calibration the cube is too small for. residuals: the
    unit of delta_e (``shapecube.analysis.calibration``), applied to both grids."""
    from shapecube.analysis.calibration import calibrate, with_delta_e
    from shapecube.analysis.grids import grid_policy

    choice = grid_policy(cube, precision_grid=precision_grid, residuals=residuals)
    cal = cal_acc = None
    if choice.available("precision"):
        cal = calibrate(cube, grids=choice, residuals=residuals)
        if choice.available("accuracy"):
            cal_acc = calibrate(with_delta_e(cube, cal), grid="accuracy", weights="robust", grids=choice,
                                residuals=residuals)
    return choice, cal, cal_acc


def cmd_compare(args) -> int:
    from shapecube.report.markdown import write_compare
    from shapecube.store.group import open_cube

    cubes = [open_cube(p) for p in args.stores]
    print(f"compare: {len(cubes)} stores, {args.bootstrap} bootstrap resamplings each ...", flush=True)
    path = write_compare(cubes, [str(p) for p in args.stores], args.out, precision_grid=args.precision_grid,
                         n_resamples=args.bootstrap, seed=args.bootstrap_seed, residuals=args.residuals)
    print(f"wrote {path}")
    return 0


def cmd_catalogue(args) -> int:
    from shapecube.store.catalogue import write_catalogue

    out = write_catalogue(args.path, args.out, float32=args.float32)
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    source = sum(f.stat().st_size for f in Path(args.path).rglob("*") if f.is_file())
    print(f"wrote {out}: {size / 2**20:.2f} MiB ({100 * size / max(source, 1):.1f}% of the store's "
          f"{source / 2**20:.1f} MiB)")
    return 0


def main(argv=None) -> int:
    from shapecube.errors import ShapecubeError

    args = build_parser().parse_args(argv)
    try:
        return {"run": cmd_run, "status": cmd_status, "report": cmd_report,
                "compare": cmd_compare, "catalogue": cmd_catalogue}[args.command](args)
    except ShapecubeError as err:
        print(f"shapecube {args.command}: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # the environment (permissions, disk full...), not a bug: one line
        print(f"shapecube {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"shapecube {args.command}: interrupted; finished chunks are kept, run again to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
