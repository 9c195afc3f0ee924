"""The README's Python snippet runs as written, at a reduced size (fewer galaxies, short
chains, a temporary store): the substitutions are checked, so a changed snippet fails here."""

import re
import warnings
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_snippet_runs(tmp_path):
    text = README.read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    subs = [
        ("n_galaxies=4096", "n_galaxies=64"),
        ("chunk=256", "chunk=32"),
        ("cube.shapecube.fit()", "cube.shapecube.fit(config=sc.FitConfig(nwalkers=12, nburn=20, nsteps=20, thin=2))"),
        ('"store/run.zarr"', repr(str(tmp_path / "run.zarr"))),
    ]
    for old, new in subs:
        assert old in code, f"the README snippet changed: {old!r} not found"
        code = code.replace(old, new)
    scope = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the coarse-grid notes of a small cube
        exec(compile(code, str(README), "exec"), scope)
    assert scope["cal"].attrs["grid"] == "coarse" and "delta_e" in scope["cal"]
    assert scope["ne"]["neff"].dims == ("mag_bin", "method")
    assert len(scope["fig"].axes) >= 4
    assert "method" not in scope["jp"].dims
