"""`shapecube report` on a blended store: the blending section (with and without the isolated
twin), its figure, and the refusal of --isolated for an isolated store."""

from __future__ import annotations

import pytest
from tests.cli_inprocess import cli

RUN = ["--galaxies", 16, "--chunk", 8, "--seed", 5, "--walkers", 12, "--burn", 30, "--steps", 30, "--sampler",
       "stretch", "--scheduler", "synchronous", "--no-progress"]


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    d = tmp_path_factory.mktemp("blend_report")
    iso, pairs = d / "iso.zarr", d / "pairs.zarr"
    assert cli("run", *RUN, "--store", iso).returncode == 0
    r = cli("run", *RUN, "--set", "sim.scene=pairs", "--set", "fit.deblend=multi", "--store", pairs)
    assert r.returncode == 0, r.stderr
    return d, iso, pairs


def test_report_of_a_pairs_store_has_the_blending_section(stores):
    d, iso, pairs = stores
    r = cli("report", pairs, "--isolated", iso, "--out", d / "rep", "--bootstrap", 5)
    assert r.returncode == 0, r.stderr
    text = (d / "rep" / "report.md").read_text()
    section = text.split("## Blending", 1)[1].split("## Figures", 1)[0]
    assert "Error inflation delta_e / delta_e(isolated)" in section and "| separation | n | lsst |" in section
    assert "delta_e_mad" in section and "Flagged or non-finite fits" in section
    assert (d / "rep" / "blending.png").stat().st_size > 10_000
    alone = cli("report", pairs, "--out", d / "rep2", "--bootstrap", 5)
    assert alone.returncode == 0
    text2 = (d / "rep2" / "report.md").read_text()
    assert "## Blending" in text2 and "Error inflation" not in text2


def test_isolated_option_refused_for_an_isolated_store(stores):
    d, iso, _ = stores
    r = cli("report", iso, "--isolated", iso, "--out", d / "rep3", "--bootstrap", 5)
    assert r.returncode != 0 and "not a blended store" in r.stderr
    plain = cli("report", iso, "--out", d / "rep4", "--bootstrap", 5)
    assert plain.returncode == 0 and "## Blending" not in (d / "rep4" / "report.md").read_text()
