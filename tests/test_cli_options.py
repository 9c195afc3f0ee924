"""The command line's options (issue 20 items 7 and 8/4): the paper preset's default store,
one name per meaning for the seeds, every option's help stating its default, ``run --list-keys``
and the keys it lists, a cheap parser, and no dashboard (nor its port message) unless asked.

The first five tests are taken from branch ``regress`` (tests/report/test_cli_regressions.py)."""

import argparse
import re
import socket
import subprocess
import sys
import warnings

import pytest
from regress_stores import TINY

from shapecube import settings
from shapecube.cli import build_parser, main


def _main(argv):
    """main() -> exit code, argparse's SystemExit included."""
    try:
        return main(argv)
    except SystemExit as err:
        return err.code


def _subparsers(parser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


# --- from branch regress: defect 7, no dashboard asked for, no port message ----------------------

def _occupy_8787():
    """A socket listening on distributed's default dashboard port (or a closed one where someone
    else holds it already: the situation under test either way)."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(("", 8787))
        sock.listen(1)
    except OSError:
        pass
    return sock


@pytest.mark.slow  # ~20 s; the same defect in process: test_local_cluster_serves_the_dashboard_only_when_asked
def test_local_run_says_nothing_about_dashboard_port(tmp_path):
    """A local run while port 8787 is taken (by this test, or by anyone): no 'Port 8787 is
    already in use' (no dashboard was asked for). ~20 s: a LocalCluster of one worker."""
    sock = _occupy_8787()
    try:
        args = [a for a in TINY if a not in ("--scheduler", "synchronous")]
        r = subprocess.run([sys.executable, "-m", "shapecube.cli", "run", "--galaxies", "2", "--chunk", "2", *args,
                            "--workers", "1", "--store", str(tmp_path / "p.zarr")],
                           capture_output=True, text=True, timeout=300)
    finally:
        sock.close()
    assert r.returncode == 0, r.stderr[-3000:]
    assert "8787" not in r.stdout + r.stderr, r.stderr[-3000:]


# --- from branch regress: defect 8, defaults, seeds, help ------------------------------------------

def test_paper_preset_does_not_write_to_quick_store(capsys):
    """`run --preset paper` without --store: the default store follows the preset, or --store is
    required; never store/quick.zarr."""
    try:
        args = build_parser().parse_args(["run", "--preset", "paper"])
    except SystemExit:
        return  # --store required with this preset
    rc = main(["run", "--preset", "paper", "--print-config"])
    printed = capsys.readouterr().out
    assert rc == 0
    assert "quick.zarr" not in printed, printed
    if args.store is not None:
        assert "quick" not in str(args.store) and "paper" in str(args.store), args.store
    else:  # resolved later: the effective configuration says where it writes
        assert re.search(r"paper\S*\.zarr", printed), printed


@pytest.mark.parametrize("command", ["report", "compare"])
def test_report_and_compare_take_bootstrap_seed(command):
    """`--seed` is the master seed of `run`; the bootstrap's seed of report/compare has its own name."""
    argv = [command, "x.zarr", "--bootstrap-seed", "3"] + (["--out", "o"] if command == "compare" else [])
    try:
        args = build_parser().parse_args(argv)
    except SystemExit:
        pytest.fail(f"`shapecube {command}` has no --bootstrap-seed")
    assert 3 in vars(args).values()


def test_every_option_help_states_its_default():
    missing = []
    for name, sub in _subparsers(build_parser()).items():
        for action in sub._actions:
            if isinstance(action, (argparse._HelpAction, argparse._StoreTrueAction, argparse._StoreFalseAction)):
                continue
            if action.default is None or action.default is argparse.SUPPRESS or not action.option_strings:
                continue
            text = action.help or ""
            if "%(default)" not in text and "default" not in text.lower():
                missing.append(f"{name} {'/'.join(action.option_strings)} (default {action.default!r})")
    assert not missing, "help texts not stating the default: " + "; ".join(missing)


def test_set_help_points_to_list_keys_and_list_keys_prints_them(capsys):
    run = _subparsers(build_parser())["run"]
    (settings_action,) = [a for a in run._actions if "--set" in a.option_strings]
    assert "--list-keys" in (settings_action.help or ""), settings_action.help
    rc = _main(["run", "--list-keys"])
    out = capsys.readouterr().out
    assert rc == 0, "`shapecube run --list-keys` failed"
    for key in ("fit.nwalkers", "fit.nburn", "lsst.", "euclid.", "sim."):
        assert key in out, f"{key!r} not listed:\n{out}"


# --- further checks of the same defects -------------------------------------------------------------

def test_store_default_follows_each_preset_and_help_says_so(capsys):
    for preset in ("quick", "paper"):
        assert main(["run", "--preset", preset, "--print-config"]) == 0
        header = capsys.readouterr().out.split("\n[", 1)[0]
        assert f"--store store/{preset}.zarr" in header, header
    assert main(["run", "--preset", "paper", "--store", "elsewhere.zarr", "--print-config"]) == 0
    assert "--store elsewhere.zarr" in capsys.readouterr().out
    (store,) = [a for a in _subparsers(build_parser())["run"]._actions if "--store" in a.option_strings]
    assert "store/PRESET.zarr" in store.help, store.help


def test_every_option_help_states_default_or_requirement():
    """Stricter than the regress test: options without a stored default (None) too; only plain
    flags (store_true) and the hidden renamed option are exempt."""
    missing = []
    for name, sub in _subparsers(build_parser()).items():
        for action in sub._actions:
            if not action.option_strings or action.help == argparse.SUPPRESS or isinstance(
                    action, (argparse._HelpAction, argparse._StoreTrueAction)):
                continue
            text = (action.help or "").lower()
            if "default" not in text and not (action.required and "required" in text):
                missing.append(f"{name} {'/'.join(action.option_strings)}")
    assert not missing, "help texts saying neither default nor required: " + "; ".join(missing)


@pytest.mark.parametrize("option,unit", [("--chunk", "galaxies"), ("--galaxies", "galaxies"), ("--burn", "steps"),
                                         ("--steps", "steps"), ("--workers", "processes")])
def test_count_options_name_their_unit(option, unit):
    (action,) = [a for a in _subparsers(build_parser())["run"]._actions if option in a.option_strings]
    assert unit in action.help.lower() or unit.upper() == action.metavar, (option, action.help)


@pytest.mark.parametrize("command", ["report", "compare"])
def test_seed_in_report_and_compare_is_refused_naming_bootstrap_seed(command, capsys):
    argv = [command, "x.zarr", "--seed", "3"] + (["--out", "o"] if command == "compare" else [])
    assert _main(argv) == 2
    err = capsys.readouterr().err
    assert "--bootstrap-seed" in err and "master seed" in err, err


def test_run_seed_is_still_the_master_seed(capsys):
    assert main(["run", "--seed", "7", "--print-config"]) == 0
    assert "--seed 7" in capsys.readouterr().out


def test_every_listed_key_accepts_its_listed_default(capsys):
    """Each row of --list-keys: KEY TYPE DEFAULT; `--set KEY=DEFAULT` is accepted, and (but for
    a zeta, which records depth_definition = "given") prints the same configuration as no --set."""
    assert main(["run", "--list-keys"]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()[1:]]
    listed = [r[0] for r in rows]
    assert listed == settings.keys()
    assert main(["run", "--print-config"]) == 0
    plain = capsys.readouterr().out
    for row in rows:
        key, default = row[0], _default_column(row)
        rc = _main(["run", "--set", f"{key}={default}", "--print-config"])
        cap = capsys.readouterr()
        assert rc == 0, f"--set {key}={default}: {cap.err}"
        if not key.endswith(".zeta"):
            assert cap.out == plain, f"--set {key}={default} changed the configuration"


def _default_column(row):
    """The DEFAULT column of a --list-keys row (KEY, TYPE of one or three words, DEFAULT, UNIT...)."""
    rest = row[1:]
    typ_words = 3 if len(rest) >= 3 and rest[1] == "or" else 1
    return rest[typ_words]


def test_list_keys_states_types_and_units(capsys):
    assert main(["run", "--list-keys"]) == 0
    lines = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()[1:]}
    assert re.search(r"\bfloat\s+0\.7\s+arcsec$", lines["lsst.psf_fwhm"]), lines["lsst.psf_fwhm"]
    assert re.search(r"\bfloat or none\s+20\.5\s", lines["lsst.sky_brightness"]), lines["lsst.sky_brightness"]
    assert re.search(r"\bint\s+50\s+walkers$", lines["fit.nwalkers"]), lines["fit.nwalkers"]
    assert re.search(r"\bs per exposure$", lines["euclid.exposure_time"]), lines["euclid.exposure_time"]


def test_building_the_parser_imports_nothing_more():
    """--help stays as cheap as importing the package: build_parser() imports no module of its own
    (the subcommands import theirs when they run)."""
    code = ("import sys, shapecube.cli as c; before = set(sys.modules); c.build_parser(); "
            "print(sorted(set(sys.modules) - before))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", f"build_parser imported: {r.stdout}"


# --- the dashboard when asked ------------------------------------------------------------------------

def test_dashboard_with_threads_is_refused(capsys):
    assert main(["run", "--dashboard", "--scheduler", "threads", "--print-config"]) == 2
    err = capsys.readouterr().err
    assert "--dashboard" in err and "threads" in err, err


def test_local_cluster_serves_the_dashboard_only_when_asked():
    """No dashboard: the scheduler's HTTP server has no /status page and no port warning even with
    8787 taken; asked (on a free port): the link answers. ~15 s: two LocalClusters of one worker."""
    import urllib.error
    import urllib.request

    from shapecube.store.runner import local_cluster

    sock = _occupy_8787()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            with local_cluster(1) as client:
                port = client.cluster.scheduler.http_server.port
                assert port != 8787
                with pytest.raises(urllib.error.HTTPError, match="404"):
                    urllib.request.urlopen(f"http://127.0.0.1:{port}/status", timeout=30)
        assert not [w for w in caught if "already in use" in str(w.message)], [str(w.message) for w in caught]
    finally:
        sock.close()
    with local_cluster(1, dashboard_address="127.0.0.1:0") as client:
        link = client.dashboard_link
        assert link.startswith("http://127.0.0.1:") and link.endswith("/status"), link
        with urllib.request.urlopen(link, timeout=30) as page:
            assert page.status == 200


# --- the reproduction's sampler, as recorded ----------------------------------------------------------

def test_docs_name_the_sampler_the_reproduction_recorded():
    """docs/results/report.md holds the run's recorded fit_config; scripts/reproduce.sh's default,
    docs/results/README.md and docs/decisions.md say that sampler (they disagreed: "keeps emcee")."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    (sampler,) = re.findall(r'"sampler": "([\w-]+)"', (root / "docs/results/report.md").read_text())
    assert re.search(rf"^SAMPLER=\$\{{SAMPLER:-{sampler}\}}$", (root / "scripts/reproduce.sh").read_text(), re.M)
    results = (root / "docs/results/README.md").read_text()
    assert f"- Sampler: `--sampler {sampler}`" in results
    assert f"--sampler {sampler} --store STORE" in results
    decisions = " ".join((root / "docs/decisions.md").read_text().split())
    said = re.findall(r"the reproduction (?:in docs/results )?(?:keeps|used|uses)[^;.]*?(?:plain )?`?(emcee|stretch-da|"
                      r"stretch)\b", decisions)
    assert said and set(said) == {sampler}, said
