"""Mutation-testing pass (cosmic-ray) over the grid policy, the calibration kernels, N_eff and
the store's verification, each against the fast unit tests that cover it.

    pip install -e '.[dev,mutation]'          # cosmic-ray is an optional extra, not in dev
    python scripts/mutation.py [--targets grids,neff] [--jobs 2] [--python PY] [--work DIR]
                               [--stride grids=1,...]   # every mutant kept of grids
    python scripts/mutation.py --recheck --targets grids  # re-run its survivors against today's tests
    python scripts/mutation.py --summary                  # the table of the sessions in --work

Why cosmic-ray: it rewrites the module file in place per mutant and runs a shell command, so
the numba ``@njit(cache=True)`` kernels are compiled from the mutated source (numba's cache
notices the changed file); mutmut 3's trampolines do not compile under numba.

Safety: the mutants are applied to a scratch COPY of ``src/`` and ``tests/`` under ``--work``
(default /tmp/shapecube-mutation), never to the checkout the script is run from.

Size (measured on 2 shared cores, see tests/MUTATION.md): cosmic-ray's full operator set gives
~3,300 mutants for these four modules (ten replacements of every binary operator, eight of
every comparison), at 5-20 s a mutant (Python start-up with xarray/dask/numba is ~3-8 s alone).
To fit within an hour on 2 cores the pass keeps ONE replacement per operator site (+ <-> -,
* <-> /, // -> /, ** -> *, % -> //, & <-> |; < <-> <=, > <-> >=, == <-> !=, is <-> is not,
in <-> not in; deleting a ``not``/unary minus), plus AddNot, the boolean/number replacers,
break/continue, the exception replacer and the zero-iteration loop; and it SKIPS mutants inside
message text (f-strings, the arguments of ``raise``/``warn``) and ``RemoveDecorator`` (removing
``@njit`` runs the same Python code: equivalent up to speed), and of each NumberReplacer pair
(+1, -1) keeps the first: 179 / 337 / 66 / 110 mutants are kept. Of those it runs every
``STRIDE``-th in source order (grids 3, calibration kernels 6, neff 2, verify 3): 60 + 57 + 33 + 37
= 187 mutants at the measured ~30 s each (28-37 s on 2 shared cores: one pytest start per mutant,
numba recompiling the kernels), two lanes: ~47 min. ``--stride target=1`` runs all. Targets run ``--jobs`` at a time
(each sequential, its own scratch copy); each mutant has a timeout (the last entry of ``TARGETS``, > 3x the
target's baseline). Output: a table (target, mutants, killed, survived, timeouts) on stdout and
the survivors' diffs in ``<work>/<target>.survivors.txt``.
"""

from __future__ import annotations

import argparse
import ast
import concurrent.futures
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: target -> (module, fast test files/ids, per-mutant timeout in s)
TARGETS = {
    "grids": ("src/shapecube/analysis/grids.py",
              ["tests/analysis/test_grids.py", "tests/analysis/test_calibrate.py::test_grid_policy_rule_and_its_limits"], 120),
    "calibration_kernels": ("src/shapecube/analysis/calibration_kernels.py",
                            ["tests/analysis/test_calibration_kernels.py"], 180),
    "neff": ("src/shapecube/analysis/neff.py", ["tests/analysis/test_neff.py"], 120),
    "verify": ("src/shapecube/store/verify.py", ["tests/store/test_verify_units.py"], 180),
}

#: every n-th kept mutant only (source order): the kernels' mutants are many and slow (numba recompiles)
STRIDE = {"grids": 3, "calibration_kernels": 6, "neff": 2, "verify": 3}

#: operators kept (everything else is skipped; module docstring)
KEEP = re.compile(
    r"core/(ReplaceBinaryOperator_(Add_Sub|Sub_Add|Mul_Div|Div_Mul|FloorDiv_Div|Pow_Mul|Mod_FloorDiv"
    r"|BitAnd_BitOr|BitOr_BitAnd)"
    r"|ReplaceComparisonOperator_(Lt_LtE|LtE_Lt|Gt_GtE|GtE_Gt|Eq_NotEq|NotEq_Eq|Is_IsNot|IsNot_Is"
    r"|In_NotIn|NotIn_In)"
    r"|ReplaceUnaryOperator_Delete_(Not|USub|Invert)"
    r"|AddNot|ReplaceTrueWithFalse|ReplaceFalseWithTrue|ReplaceAndWithOr|ReplaceOrWithAnd"
    r"|ReplaceBreakWithContinue|ReplaceContinueWithBreak|ExceptionReplacer|NumberReplacer"
    r"|ZeroIterationForLoop)$")


def message_spans(source: str) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """(start, end) (line, col) spans of message text: f-strings and the arguments of ``raise``
    and of ``warn(...)`` calls."""
    spans = []
    for node in ast.walk(ast.parse(source)):
        nodes = []
        if isinstance(node, ast.JoinedStr):
            nodes = [node]
        elif isinstance(node, ast.Raise) and isinstance(node.exc, ast.Call):
            nodes = list(node.exc.args)
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) == "warn":
            nodes = list(node.args)
        spans += [((n.lineno, n.col_offset), (n.end_lineno, n.end_col_offset)) for n in nodes]
    return spans


def _inside(pos, spans) -> bool:
    return any(a <= tuple(pos) <= b for a, b in spans)


def skip_filtered(session: Path, module: Path, stride: int = 1) -> tuple[int, int]:
    """Mark the operators not kept and the message-text mutants as skipped, and with ``stride``
    > 1 keep only every stride-th of the rest (in source order); (kept, skipped)."""
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import WorkerOutcome, WorkResult

    spans = message_spans(module.read_text())
    kept = skipped = 0
    with use_db(str(session), WorkDB.Mode.open) as db:
        skip, seen = [], set()
        items = sorted(db.work_items, key=lambda w: (tuple(w.mutations[0].start_pos), w.mutations[0].operator_name,
                                                      w.mutations[0].occurrence))
        for item in items:
            m = item.mutations[0]
            site = (m.operator_name, tuple(m.start_pos))
            if not KEEP.match(m.operator_name) or _inside(m.start_pos, spans) or site in seen:
                skip.append(item.job_id)  # NumberReplacer: one of its two (+1, -1) per number
                continue
            seen.add(site)
            kept += 1
            if stride > 1 and kept % stride != 1:
                skip.append(item.job_id)
        kept = len(items) - len(skip)
        skipped = len(skip)
        if skip:
            db.set_multiple_results(skip, WorkResult(worker_outcome=WorkerOutcome.SKIPPED))
    return kept, skipped


def scratch_copy(work: Path, target: str) -> Path:
    dest = work / target
    shutil.rmtree(dest, ignore_errors=True)
    dest.mkdir(parents=True)
    for part in ("src", "tests", "pyproject.toml"):
        src = ROOT / part
        if src.is_dir():
            shutil.copytree(src, dest / part, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", ".hypothesis"))
        else:
            shutil.copy2(src, dest / part)
    return dest


def run_target(target: str, python: str, work: Path, stride=None) -> dict:
    module_rel, tests, timeout = TARGETS[target]
    tree = scratch_copy(work, target)
    module = tree / module_rel
    test_cmd = (f"cd {tree} && PYTHONPATH={tree}/src NUMBA_NUM_THREADS=1 {python} -m pytest -p no:xdist -x -q "
                f"-p no:cacheprovider -W ignore::UserWarning {' '.join(tests)}")
    cr_cmd = f"bash -c {shlex.quote(test_cmd)}"  # cosmic-ray runs the command without a shell
    config = work / f"{target}.toml"
    config.write_text(
        "[cosmic-ray]\n"
        f"module-path = {json.dumps(str(module))}\n"
        f"timeout = {float(timeout)}\n"
        "excluded-modules = []\n"
        f"test-command = {json.dumps(cr_cmd)}\n"
        "[cosmic-ray.distributor]\n"
        'name = "local"\n')
    session = work / f"{target}.sqlite"
    session.unlink(missing_ok=True)
    cr = str(Path(sys.executable).with_name("cosmic-ray"))
    t0 = time.monotonic()
    base = subprocess.run(test_cmd, shell=True, capture_output=True, text=True)
    t_base = time.monotonic() - t0
    if base.returncode != 0:
        raise SystemExit(f"{target}: the unmutated tests fail:\n{base.stdout[-3000:]}{base.stderr[-3000:]}")
    subprocess.run([cr, "init", str(config), str(session)], check=True, cwd=tree)
    kept, skipped = skip_filtered(session, module, (stride or {}).get(target, STRIDE.get(target, 1)))
    subprocess.run([cr, "exec", str(config), str(session)], check=True, cwd=tree)
    return summarise(target, session, work, time.monotonic() - t0, t_base, skipped)


def summarise(target, session, work, wall, t_base, skipped) -> dict:
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import TestOutcome, WorkerOutcome

    row = {"target": target, "mutants": 0, "killed": 0, "survived": 0, "timeouts": 0, "incompetent": 0,
           "skipped": skipped, "baseline_s": round(t_base, 1), "wall_s": round(wall)}
    lines = []
    with use_db(str(session), WorkDB.Mode.open) as db:
        items = {w.job_id: w for w in db.work_items}
        for job_id, res in db.results:
            if res.worker_outcome == WorkerOutcome.SKIPPED:
                continue
            row["mutants"] += 1
            if res.output == "timeout":  # cosmic_ray.testing: a timeout counts as killed, output "timeout"
                row["timeouts"] += 1
            elif res.test_outcome == TestOutcome.SURVIVED:
                row["survived"] += 1
                m = items[job_id].mutations[0]
                lines.append(f"### {job_id} {m.operator_name} line {m.start_pos[0]} (occurrence {m.occurrence})\n"
                             f"{res.diff}\n")
            elif res.test_outcome == TestOutcome.INCOMPETENT:
                row["incompetent"] += 1
            else:
                row["killed"] += 1
    (work / f"{target}.survivors.txt").write_text("\n".join(lines))
    return row


def recheck(target: str, python: str, work: Path) -> list[tuple[str, str, int, str]]:
    """Re-run the survivors of ``<work>/<target>.sqlite`` against the current tests (a fresh
    scratch copy): (job id, operator, line, killed|survived) each."""
    import attrs
    from cosmic_ray.mutating import mutate_and_test
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import TestOutcome

    module_rel, tests, timeout = TARGETS[target]
    tree = scratch_copy(work, f"{target}-recheck")
    test_cmd = (f"cd {tree} && PYTHONPATH={tree}/src NUMBA_NUM_THREADS=1 {python} -m pytest -p no:xdist -x -q "
                f"-p no:cacheprovider -W ignore::UserWarning {' '.join(tests)}")
    with use_db(str(work / f"{target}.sqlite"), WorkDB.Mode.open) as db:
        items = {w.job_id: w for w in db.work_items}
        survivors = [items[j] for j, r in db.results if r.test_outcome == TestOutcome.SURVIVED]
    out = []
    for item in survivors:
        m = attrs.evolve(item.mutations[0], module_path=tree / module_rel)
        res = mutate_and_test([m], f"bash -c {shlex.quote(test_cmd)}", timeout)
        fate = "survived" if res.test_outcome == TestOutcome.SURVIVED else "killed"
        out.append((item.job_id, m.operator_name, m.start_pos[0], fate))
        print(f"{target} {item.job_id} {m.operator_name} line {m.start_pos[0]}: {fate}", flush=True)
    return out


def _n_skipped(session: Path) -> int:
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import WorkerOutcome

    with use_db(str(session), WorkDB.Mode.open) as db:
        return sum(r.worker_outcome == WorkerOutcome.SKIPPED for _, r in db.results)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", default=",".join(TARGETS), help="comma-separated, in this order")
    ap.add_argument("--jobs", type=int, default=2, help="targets run at once (one core each)")
    ap.add_argument("--python", default=sys.executable, help="the interpreter with shapecube's dependencies")
    ap.add_argument("--stride", default="", help="target=n,...: run every n-th kept mutant (default: STRIDE)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/shapecube-mutation"))
    ap.add_argument("--recheck", action="store_true", help="re-run the survivors of an earlier pass in --work")
    ap.add_argument("--summary", action="store_true", help="print the table of the sessions already in --work")
    args = ap.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    targets = [t for t in args.targets.split(",") if t]
    args.stride = {k: int(v) for k, v in (kv.split("=") for kv in args.stride.split(",") if kv)}
    t0 = time.monotonic()
    if args.recheck:
        for t in targets:
            recheck(t, args.python, args.work)
        return 0
    if args.summary:
        rows = [summarise(t, args.work / f"{t}.sqlite", args.work, 0, 0, _n_skipped(args.work / f"{t}.sqlite"))
                for t in targets if (args.work / f"{t}.sqlite").exists()]
    else:
        with concurrent.futures.ThreadPoolExecutor(args.jobs) as ex:
            rows = list(ex.map(lambda t: run_target(t, args.python, args.work, args.stride), targets))
    cols = ["target", "mutants", "killed", "survived", "timeouts", "incompetent", "skipped", "baseline_s", "wall_s"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(str(r[c]) for c in cols) + " |")
    print(f"total wall time: {time.monotonic() - t0:.0f} s; survivors: {args.work}/<target>.survivors.txt")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    sys.exit(main())
