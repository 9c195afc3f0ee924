"""Every setting on the command line and in a file (shapecube.settings, `shapecube run --set /
--config / --print-config`), recorded in the store and enforced on resume."""

import json

import pytest

import shapecube as sc
from shapecube import settings as config
from shapecube.store.group import open_cube

TINY = ["run", "--galaxies", "4", "--chunk", "4", "--walkers", "12", "--burn", "4", "--steps", "4", "--seed", "3",
        "--no-progress", "--scheduler", "synchronous"]


class _Result:
    def __init__(self, returncode, stdout, stderr):
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


@pytest.fixture
def cli(capsys):
    """`shapecube ...` in this process (cheaper than a subprocess): returncode, stdout, stderr."""
    from shapecube.cli import main

    def run(*args):
        capsys.readouterr()
        rc = main(list(args))
        out = capsys.readouterr()
        return _Result(rc, out.out, out.err)

    return run


def test_keys_cover_every_field():
    import dataclasses

    ks = config.keys()
    assert {f"lsst.{f.name}" for f in dataclasses.fields(sc.Survey)} <= set(ks)
    assert {f"euclid.{f.name}" for f in dataclasses.fields(sc.Survey)} <= set(ks)
    assert {f"fit.{f.name}" for f in dataclasses.fields(sc.FitConfig)} <= set(ks)
    assert {"sim.random_rotation", "sim.weight_includes_source", "sim.shear_sigma", "sim.catalogue"} <= set(ks)


def test_coercion_and_precedence():
    toml = config.parse_toml('[fit]\nnwalkers = 20\nsampler = "stretch"\n[lsst]\npsf_fwhm = 1\n')
    assert toml == {"fit.nwalkers": 20, "fit.sampler": "stretch", "lsst.psf_fwhm": 1.0}
    sets = config.parse_set(["fit.nwalkers=30", "sim.random_rotation=true", "lsst.psf_width_is=sigma"])
    sim, fit = config.resolve({"fit.nwalkers": 16, "fit.nsteps": 5}, toml, sets)  # later wins
    assert fit.nwalkers == 30 and fit.sampler == "stretch" and fit.nsteps == 5 and fit.thin == 5
    assert sim.random_rotation is True and sim.lsst.psf_width_is == "sigma" and sim.lsst.psf_fwhm == 1.0
    assert config.diff(config.flatten(sim, fit), config.flatten(sc.SimConfig(), sc.FitConfig())) == [
        "lsst.psf_fwhm", "lsst.psf_width_is", "sim.random_rotation", "fit.nwalkers", "fit.nsteps", "fit.thin",
        "fit.sampler"]


@pytest.mark.parametrize("items,match", [
    (["lsst.psf_fwhn=0.8"], "unknown setting 'lsst.psf_fwhn'; did you mean lsst.psf_fwhm"),
    (["cosmos.size=1"], "unknown setting 'cosmos.size'"),
    (["fit.nwalkers=many"], "fit.nwalkers: expected int"),
    (["fit.nwalkers=13"], "fit.nwalkers = 13: FitConfig.nwalkers must be even"),
    (["lsst.psf_fwhm=-0.7"], "lsst.psf_fwhm = -0.7: .*psf_fwhm must be a positive number"),
    (["euclid.psf_width_is=hwhm"], "euclid.psf_width_is = 'hwhm'"),
    (["sim.random_rotation=maybe"], "sim.random_rotation: expected bool"),
    (["fit.nsteps"], "--set expects KEY=VALUE"),
])
def test_bad_settings_named(items, match):
    with pytest.raises(sc.ConfigError, match=match):
        config.resolve(config.parse_set(items))


def test_bad_toml_named(tmp_path):
    with pytest.raises(sc.ConfigError, match=r"unknown table \[survey\]"):
        config.parse_toml("[survey]\nx = 1\n")
    with pytest.raises(sc.ConfigError, match="fit.nwalkers: expected int"):
        config.parse_toml("[fit]\nnwalkers = 12.5\n")
    with pytest.raises(sc.ConfigError, match="not valid TOML"):
        config.parse_toml("[fit\n")
    with pytest.raises(sc.ConfigError, match="cannot read"):
        config.load_toml(tmp_path / "missing.toml")


def test_toml_round_trip_identical():
    sim, fit = config.resolve(config.parse_set(
        ["lsst.psf_width_is=sigma", "euclid.depth_definition=sky", "fit.nsteps=7", "sim.catalogue=/x/y.fits",
         "fit.lm_ftol=1e-12", "sim.shear_sigma=0.05"]))
    text = config.to_toml(sim, fit, header="test")
    assert config.resolve(config.parse_toml(text)) == (sim, fit)
    assert config.resolve(config.parse_toml(config.to_toml(sc.SimConfig(), sc.FitConfig()))) == (
        sc.SimConfig(), sc.FitConfig())


def test_cli_set_config_round_trip_and_refusal(tmp_path, cli):
    """--config and --set go into the store's attrs and come back; --print-config of that run,
    fed back with --config, is the identical configuration; the store refuses a run without the
    setting, naming the key; unknown keys and bad values are one-line errors (exit 2)."""
    cfg = tmp_path / "run.toml"
    cfg.write_text('[fit]\nsampler = "stretch"\n[sim]\nshear_sigma = 0.03\n')
    store = tmp_path / "s.zarr"
    sets = ["--config", str(cfg), "--set", "lsst.psf_width_is=sigma", "--set", "euclid.psf_fwhm=0.1"]
    r = cli(*TINY, *sets, "--store", str(store))
    assert r.returncode == 0, r.stderr
    sim, fit = config.from_attrs(open_cube(store).attrs)
    assert (sim.lsst.psf_width_is, sim.euclid.psf_fwhm, sim.shear_sigma) == ("sigma", 0.1, 0.03)
    assert fit.sampler == "stretch" and (fit.nwalkers, fit.nburn, fit.nsteps, fit.thin) == (12, 4, 4, 4)
    # the changed Euclid PSF re-derives the "aperture" zero point
    assert sim.euclid.depth_definition == "aperture" and sim.euclid.zeta != sc.EUCLID.zeta

    printed = cli(*TINY, *sets, "--print-config")
    assert printed.returncode == 0 and "[lsst]" in printed.stdout and 'psf_width_is = "sigma"' in printed.stdout
    back = tmp_path / "printed.toml"
    back.write_text(printed.stdout)
    assert config.resolve(config.load_toml(back)) == (sim, fit)
    again = cli(*TINY, "--config", str(back), "--print-config")
    assert again.returncode == 0 and again.stdout == printed.stdout

    r = cli(*TINY, "--config", str(cfg), "--set", "euclid.psf_fwhm=0.1", "--store", str(store))
    assert r.returncode == 2 and "different run" in r.stderr and "lsst.psf_width_is" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    r = cli(*TINY, "--set", "lsst.psf_fwhmx=1", "--store", str(tmp_path / "t.zarr"))
    assert r.returncode == 2 and "unknown setting 'lsst.psf_fwhmx'" in r.stderr
    r = cli(*TINY, "--set", "fit.nwalkers=13", "--store", str(tmp_path / "t.zarr"))
    assert r.returncode == 2 and "fit.nwalkers = 13" in r.stderr
    assert not (tmp_path / "t.zarr").exists()


def test_old_records_still_match():
    """A record written before a Survey field existed reads as the built-in survey's value, so
    such a store is not refused for a field it never had."""
    new = sc.SimConfig().to_dict()
    old = json.loads(json.dumps(new))
    for s in ("lsst", "euclid"):
        del old[s]["depth_definition"], old[s]["sky_brightness"]
    a = {"simulation_config": json.dumps(new, sort_keys=True)}
    b = {"simulation_config": json.dumps(old, sort_keys=True)}
    assert config.attrs_diff(a, b, ["simulation_config"]) == []
    old["lsst"]["psf_fwhm"] = 0.8
    b = {"simulation_config": json.dumps(old, sort_keys=True)}
    assert config.attrs_diff(a, b, ["simulation_config"]) == ["lsst.psf_fwhm"]
