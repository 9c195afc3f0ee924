"""The cube at scale: lazy map_blocks fits, the resumable store, distributed, the CLI."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import dask
import numpy as np
import pytest
import xarray as xr
from cli_inprocess import cli

import shapecube as sc
from shapecube.fit.batch import fit_galaxies
from shapecube.schema import FIT_VARIABLES
from shapecube.store.group import open_cube, store_status
from shapecube.store.verify import verify_store
from shapecube.testing import assert_stores_equal

FAST = sc.FitConfig(nwalkers=12, nburn=10, nsteps=10)  # what RUN_ARGS ask the CLI for


class CountingScheduler:
    """A dask scheduler that counts how often it is asked to compute (flox's guard)."""

    def __init__(self):
        self.calls = 0

    def __call__(self, dsk, keys, **kwargs):
        self.calls += 1
        return dask.get(dsk, keys, **kwargs)


def test_fit_graph_is_lazy():
    counter = CountingScheduler()
    with dask.config.set(scheduler=counter):
        cube = sc.simulate(16, seed=2, chunk=8).shapecube.fit(config=FAST)
    assert counter.calls == 0
    for name, (dims, dtype, _, _) in FIT_VARIABLES.items():
        var = cube[name]
        assert var.dims == ("galaxy",) + dims and var.dtype == dtype
        assert var.chunks[0] == (8, 8) and all(len(c) == 1 for c in var.chunks[1:])
        assert var.attrs["units"] and var.attrs["long_name"]
    assert list(cube.method.values) == ["lsst", "euclid", "catcomb", "jointpix"]
    assert sc.FitConfig.from_dict(__import__("json").loads(cube.attrs["fit_config"])) == FAST


def test_map_blocks_equals_plain_loop():
    cube = sc.simulate(6, seed=3, chunk=4)
    fitted = cube.shapecube.fit(config=FAST).compute()
    truth = cube.compute()
    for g in range(6):
        images = {s: truth[f"image_{s}"].values[g : g + 1] for s in ("lsst", "euclid")}
        weights = {s: truth[f"weight_{s}"].values[g : g + 1] for s in ("lsst", "euclid")}
        res = fit_galaxies(images, weights, truth.e_lensed.values[g : g + 1], np.array([g]), 3, config=FAST)
        for name in FIT_VARIABLES:
            np.testing.assert_array_equal(fitted[name].values[g], res[name][0], err_msg=name)


def _cli(*args):
    """`shapecube *args` in this process (tests/cli_inprocess.py)."""
    return cli(*args)


RUN_ARGS = ["run", "--galaxies", "24", "--chunk", "4", "--walkers", "12", "--burn", "10", "--steps", "10",
            "--seed", "7", "--no-progress"]


@pytest.fixture(scope="module")
def reference_store(tmp_path_factory):
    path = tmp_path_factory.mktemp("ref") / "ref.zarr"
    r = _cli(*RUN_ARGS, "--scheduler", "synchronous", "--store", str(path))
    assert r.returncode == 0, r.stderr
    return path


def test_kill_and_resume(tmp_path, reference_store):
    path = tmp_path / "run.zarr"
    proc = subprocess.Popen([sys.executable, "-m", "shapecube.cli", *RUN_ARGS, "--scheduler", "synchronous",
                             "--store", str(path)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    done = 0
    while time.time() < deadline:
        if path.exists() and (path / "status").exists():
            try:
                done = store_status(path)["chunks_done"]
            except sc.StoreError:
                done = 0
            if done >= 2:
                break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    st = store_status(path)
    assert 2 <= st["chunks_done"] < st["chunks_total"], "the kill should land part-way"
    before = open_cube(path).compute()
    finished = before.status.values.astype(bool)
    r = _cli(*RUN_ARGS, "--scheduler", "synchronous", "--store", str(path))
    assert r.returncode == 0, r.stderr
    after = open_cube(path).compute()
    # finished chunks were not recomputed: their write times are unchanged
    np.testing.assert_array_equal(after.done_at.values[finished], before.done_at.values[finished])
    assert_stores_equal(path, reference_store)


def test_local_cluster_matches_local_scheduler(tmp_path, reference_store):
    path = tmp_path / "dist.zarr"
    r = _cli(*RUN_ARGS, "--scheduler", "local", "--workers", "2", "--store", str(path))
    assert r.returncode == 0, r.stderr
    assert_stores_equal(path, reference_store)


def test_different_arguments_refused(tmp_path, reference_store):
    before = open_cube(reference_store).compute()
    r = _cli(*[a if a != "7" else "8" for a in RUN_ARGS], "--store", str(reference_store))
    assert r.returncode == 2 and "different run" in r.stderr and "seed" in r.stderr
    r = _cli(*[a if a != "12" else "14" for a in RUN_ARGS], "--store", str(reference_store))
    assert r.returncode == 2 and "fit.nwalkers" in r.stderr  # the setting is named
    xr.testing.assert_identical(open_cube(reference_store).compute(), before)


def test_store_of_something_else_via_cli(tmp_path):
    other = tmp_path / "other.zarr"
    xr.Dataset({"x": ("a", np.arange(3))}).to_zarr(other, zarr_format=3)
    r = _cli(*RUN_ARGS, "--store", str(other))
    assert r.returncode == 2 and "not one written by shapecube" in r.stderr
    assert xr.open_zarr(other).x.values.tolist() == [0, 1, 2]


class read_only:
    """Make a folder read-only even for root (whose writes ignore permission bits): chattr +i."""

    def __init__(self, path: Path):
        self.path = path

    def __enter__(self):
        if os.geteuid() != 0:
            os.chmod(self.path, 0o555)
            return self.path
        r = subprocess.run(["chattr", "+i", str(self.path)], capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"cannot make a folder read-only for root here: {r.stderr.strip()}")
        return self.path

    def __exit__(self, *exc):
        if os.geteuid() == 0:
            subprocess.run(["chattr", "-i", str(self.path)], check=True)
        else:
            os.chmod(self.path, 0o755)


def test_read_only_paths(tmp_path, reference_store):
    import shutil

    ro = tmp_path / "ro"
    ro.mkdir()
    cube = sc.simulate(24, seed=7, chunk=4).shapecube.fit(config=FAST)
    with read_only(ro):
        with pytest.raises(sc.StoreError, match="not writable"):
            cube.shapecube.to_store(ro / "run.zarr", progress=False)
    assert not (ro / "run.zarr").exists()
    # an existing store that cannot be written: refused before any work, data untouched
    copy = tmp_path / "copy.zarr"
    shutil.copytree(reference_store, copy)
    before = open_cube(copy).compute()
    with read_only(copy):
        with pytest.raises(sc.StoreError, match="not writable"):
            cube.shapecube.to_store(copy, progress=False)
    xr.testing.assert_identical(open_cube(copy).compute(), before)


def test_corrupted_chunk_detected_and_repaired(tmp_path, reference_store):
    import shutil

    path = tmp_path / "copy.zarr"
    shutil.copytree(reference_store, path)
    assert verify_store(path) == []
    victim = path / "image_lsst" / "c" / "2" / "0" / "0"
    assert victim.exists()
    victim.unlink()
    damage = verify_store(path)
    assert [(d.variable, d.start, d.stop, d.problem) for d in damage] == [("image_lsst", 8, 12, "chunk missing")]
    r = _cli("status", str(path), "--verify")
    assert r.returncode == 4 and "image_lsst: galaxies 8-11: chunk missing" in r.stdout
    r = _cli(*RUN_ARGS, "--scheduler", "synchronous", "--store", str(path), "--verify")
    assert r.returncode == 0, r.stderr
    assert verify_store(path) == []
    assert_stores_equal(path, reference_store)


def test_cli_help_and_status(reference_store):
    for args in ([], ["run"], ["status"], ["report"]):
        r = _cli(*args, "--help")
        assert r.returncode == 0 and "usage: shapecube" in r.stdout
    r = _cli("status", str(reference_store))
    assert r.returncode == 0 and "6/6 chunks done" in r.stdout and "galaxies/hour" in r.stdout
    r = _cli("run", "--galaxies", "0")
    assert r.returncode == 2 and "positive integer" in r.stderr
    r = _cli("status", "/nonexistent/store.zarr")
    assert r.returncode == 2 and "does not exist" in r.stderr


def test_shipped_chunk_does_not_grow_with_the_run():
    """What a worker receives per chunk is culled to that chunk: its size is independent of the
    number of galaxies (memory and traffic stay flat at survey scale)."""
    import cloudpickle

    from shapecube.store.runner import prepared_chunk as _prepared_chunk

    sizes = []
    for n in (1024, 65536):
        cube = sc.simulate(n, seed=1, chunk=256).shapecube.fit()
        sizes.append(len(cloudpickle.dumps(_prepared_chunk(cube, slice(256, 512)))))
    assert sizes[1] < 1.2 * sizes[0] and sizes[1] < 500_000, sizes


def test_report_command(tmp_path):
    """`shapecube report` on a store: six figures, the table, the cost; small cubes get coarser
    grids, and say so."""
    from shapecube.testing import synthetic_cube

    store = tmp_path / "syn.zarr"
    cube = synthetic_cube(3000, seed=4, noise=0.1, chunk=500)
    cube.shapecube.to_store(store, progress=False)
    out = tmp_path / "rep"
    r = _cli("report", str(store), "--out", str(out), "--bootstrap", "5")
    assert r.returncode == 0, r.stderr
    assert "coarse grids for 3,000 galaxies: precision grid 6 x 2" in r.stdout, r.stdout
    text = (out / "report.md").read_text()
    assert "mean shrinkage delta_e^lsst / delta_e^jointpix" in text and "core-hours" in text
    assert "| quantity | ours | error | paper | note |" in text and "5 bootstrap resamplings" in text
    assert all((out / f"fig{n}.png").stat().st_size > 10_000 for n in range(1, 7))


def test_report_gelman_rubin_option_refits_with_the_stores_chain_settings(tmp_path, reference_store):
    """`shapecube report --gelman-rubin G R` reads the run's chain settings from the store and
    refits (it once failed on a misnamed argument before any refit); on the 24-galaxy store a
    1 x 1 precision grid (24 >= its 20 shear bins) lets the whole report run, so the R rows must
    be in report.md."""
    r = _cli("report", str(reference_store), "--out", str(tmp_path / "rep"), "--gelman-rubin", "2", "2",
             "--bootstrap", "2", "--precision-grid", "1", "1")
    assert r.returncode == 0, r.stderr
    assert "Gelman-Rubin: 2 galaxies x 2 repeats" in r.stdout, r.stderr
    assert "Traceback" not in r.stderr and "AttributeError" not in r.stderr, r.stderr
    text = (tmp_path / "rep" / "report.md").read_text()
    assert "precision grid 1 x 1 (as asked)" in text
    assert "Gelman-Rubin R jointpix" in text, text


def test_local_scheduler_from_a_script_without_main_guard(tmp_path):
    """`to_store(scheduler="local")` in a plain script (no `if __name__ == "__main__":`): the
    spawned workers must not run the script again."""
    script = tmp_path / "noguard.py"
    store = tmp_path / "x.zarr"
    script.write_text(
        "import shapecube as sc\n"
        "cube = sc.simulate(8, seed=1, chunk=4).shapecube.fit(config=sc.FitConfig(nwalkers=12, nburn=2, nsteps=2,"
        " thin=1))\n"
        f"cube.shapecube.to_store({str(store)!r}, scheduler='local', workers=2, progress=False)\n"
        "print('ran', flush=True)\n")
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.count("ran") == 1 and "Traceback" not in r.stderr
    assert store_status(store)["chunks_done"] == 2


def test_method_helper():
    cube = sc.simulate(4, seed=1, chunk=4).shapecube.fit(config=FAST)
    one = cube.shapecube.method("jointpix")
    assert "method" not in one.dims and str(one.method.values) == "jointpix"
    xr.testing.assert_identical(one.e, cube.sel({"method": "jointpix"}).e)
    with pytest.raises(sc.CubeError, match="lsst, euclid, catcomb, jointpix"):
        cube.shapecube.method("LSST")


def test_missing_settings_are_an_error_not_a_default():
    from shapecube.schema import decode_setting
    from shapecube.testing import synthetic_cube

    cube = synthetic_cube(8, seed=1, chunk=4, stamps=True)
    with pytest.raises(sc.CubeError, match="lacks its 'simulation_config' attribute"):
        cube.shapecube.fit(config=FAST)
    with pytest.raises(sc.CubeError, match="not valid JSON"):
        decode_setting({"fit_config": "{broken"}, "fit_config")
    assert decode_setting({"fit_config": '{"a": 1}'}, "fit_config") == {"a": 1}


def test_one_seed_drives_the_fit_and_missing_seed_is_an_error():
    cube = sc.simulate(4, seed=3, chunk=4)
    fitted = cube.shapecube.fit(config=FAST)
    assert "fit_seed" not in fitted.attrs and fitted.attrs["seed"] == 3
    with pytest.raises(TypeError):
        cube.shapecube.fit(config=FAST, seed=5)  # no second seed: FitConfig(repeat=k) gives other chains
    bare = cube.copy()
    bare.attrs = {k: v for k, v in cube.attrs.items() if k != "seed"}
    with pytest.raises(sc.CubeError, match="'seed'"):
        bare.shapecube.fit(config=FAST)
