"""Run settings as dotted keys: parse, validate, merge, print as TOML, compare.

Every setting of a run is one key: ``lsst.<field>`` and ``euclid.<field>`` (every
:class:`~shapecube.sim.survey.Survey` field), ``sim.<field>`` (the other
:class:`~shapecube.sim.stamps.SimConfig` fields) and ``fit.<field>``
(:class:`~shapecube.fit.config.FitConfig`). A TOML file holds the same keys as the tables ``[lsst]``,
``[euclid]``, ``[sim]``, ``[fit]``.

Layers (later wins): the dataclass defaults, then the layers given to :func:`resolve` in order
(the command line passes: preset < ``--config`` < explicit flags such as ``--walkers`` <
``--set``). Values are coerced by the dataclass field's type (from text for ``--set``, from TOML
values for files) and validated by the dataclasses themselves; every refusal is a
:class:`~shapecube.errors.ConfigError` naming the dotted key.

Two derived settings (documented rules, both visible in the effective configuration):

* Zero point. A survey whose ``depth_definition`` is not ``"given"`` gets the zeta of that
  definition (``shapecube.sim.depth``) whenever any of its keys is set; a ``zeta`` set explicitly
  wins over any definition and records ``depth_definition = "given"``.
* ``fit.thin`` follows ``fit.nsteps`` down (thin = min(thin, nsteps)) unless it is set itself.

The effective configuration is what a store records (``simulation_config`` and ``fit_config``
JSON in its attrs, :func:`from_attrs` reads them back) and what :func:`to_toml` prints; feeding
that TOML back through :func:`load_toml` and :func:`resolve` gives the identical configuration.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import types
import typing
from pathlib import Path

from shapecube.errors import ConfigError
from shapecube.fit.config import FitConfig
from shapecube.schema import decode_setting
from shapecube.sim.stamps import SimConfig
from shapecube.sim.survey import Survey

__all__ = ["SECTIONS", "keys", "UNITS", "key_defaults", "describe_keys", "parse_set", "parse_toml", "load_toml", "resolve", "flatten", "unflatten",
           "to_toml", "diff", "from_attrs", "attrs_diff"]

SECTIONS = ("lsst", "euclid", "sim", "fit")
#: SimConfig fields that are not settings of their own (the surveys are the [lsst]/[euclid] tables)
_SIM_SKIP = ("lsst", "euclid", "surveys")


def _field_types(cls) -> dict:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _section_types(section: str) -> dict:
    if section in ("lsst", "euclid"):
        return _field_types(Survey)
    if section == "sim":
        return {k: v for k, v in _field_types(SimConfig).items() if k not in _SIM_SKIP}
    if section == "fit":
        return _field_types(FitConfig)
    raise KeyError(section)


def keys() -> list[str]:
    """Every dotted setting key, in section order."""
    return [f"{s}.{k}" for s in SECTIONS for k in _section_types(s)]


#: units of the settings that have one, by field name (the Survey's from its docstring)
UNITS = {
    "pixel_scale": "arcsec/pixel", "stamp_size": "pixels per side", "psf_fwhm": "arcsec",
    "mirror_diameter": "m", "exposure_time": "s per exposure", "sky_per_exposure": "e-/pixel per exposure",
    "zeta": "e-/(m^2 s) for an AB m0 source", "m0": "AB mag", "sky_brightness": "AB mag/arcsec^2",
    "n_exposures": "exposures", "shear_sigma": "per shear component", "nwalkers": "walkers",
    "nburn": "steps", "nsteps": "steps", "thin": "steps", "lm_max_nfev": "function evaluations",
    "psf_ngauss": "Gaussians (0 = the exact Gaussian)", "psf_oversample": "PSF samples per stamp pixel per axis (auto: per survey, resolving its PSF)",
    "psf_s2n": "matched-filter S/N of the PSF star (0 = the noiseless PSF image)",
    "psf_beta": "Moffat index", "psf_lam_nm": "nm", "psf_diam_m": "m",
    "psf_obscuration": "linear fraction of the aperture",
    "psf_nstruts": "struts", "psf_jitter_fwhm": "arcsec", "psf_e1": "reduced shear g", "psf_e2": "reduced shear g",
    "psf_fwhm_scatter": "sigma of ln FWHM",
    "registration_error": "arcsec rms per axis",
    "pair_separation": "arcsec (lo,hi drawn uniformly, or one fixed value)",
    "field_density": "galaxies per arcmin^2", "field_galaxies": "galaxies per field tile",
}


def _type_name(typ) -> str:
    nullable, base = _allows_none(typ)
    name = getattr(base, "__name__", str(base))
    return f"{name} or none" if nullable else name


def _set_text(value) -> str:
    """``value`` as ``--set`` reads it back."""
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, tuple):
        return ",".join(_set_text(v) for v in value)
    return repr(value) if isinstance(value, float) else str(value)


def key_defaults() -> dict:
    """{dotted key: default value} of every key (the dataclass defaults), in :func:`keys` order."""
    flat = flatten(SimConfig(), FitConfig())
    return {k: flat[k] for k in keys()}


def describe_keys() -> str:
    """The table that ``shapecube run --list-keys`` prints: every key, its type, its default
    (as ``--set`` reads it) and its unit."""
    defaults = key_defaults()
    rows = [("KEY", "TYPE", "DEFAULT", "UNIT")]
    for key, value in defaults.items():
        section, _, name = key.partition(".")
        rows.append((key, _type_name(_section_types(section)[name]), _set_text(value), UNITS.get(name, "")))
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r[:3], widths)) + (f"  {r[3]}" if r[3] else "") for r in rows]
    return "\n".join(line.rstrip() for line in lines) + "\n"


def _split(key: str) -> tuple[str, str, type]:
    section, _, name = key.partition(".")
    if section not in SECTIONS or not name:
        raise ConfigError(f"unknown setting {key!r}: keys are SECTION.FIELD with SECTION one of "
                          f"{', '.join(SECTIONS)} (e.g. lsst.psf_fwhm, fit.nwalkers)")
    types_ = _section_types(section)
    if name not in types_:
        close = difflib.get_close_matches(name, list(types_), n=3)
        hint = f"; did you mean {', '.join(f'{section}.{c}' for c in close)}?" if close else ""
        raise ConfigError(f"unknown setting {key!r}{hint} (the [{section}] keys are: {', '.join(types_)})")
    return section, name, types_[name]


#: the base of a setting that is a number or a word (``fit.psf_oversample``: 2, or "auto")
_INT_OR_WORD = "integer or word"


def _allows_none(typ) -> tuple[bool, object]:
    if isinstance(typ, types.UnionType) or typing.get_origin(typ) is typing.Union:
        args = typing.get_args(typ)
        rest = [a for a in args if a is not type(None)]
        base = rest[0] if len(rest) == 1 else _INT_OR_WORD if set(rest) == {int, str} else str
        return type(None) in args, base
    return False, typ


_TRUE, _FALSE = ("true", "yes", "on", "1"), ("false", "no", "off", "0")


def _coerce(key: str, value, typ, from_text: bool):
    """``value`` as the field type ``typ`` (from the text of ``--set`` or a TOML value)."""
    nullable, base = _allows_none(typ)
    if value is None or (from_text and nullable and str(value).strip().lower() in ("none", "null")):
        if nullable:
            return None
        raise ConfigError(f"{key}: a value is required (got none)")
    text = str(value).strip() if from_text else None
    bad = ConfigError(f"{key}: expected {getattr(base, '__name__', base)}, got {value!r}")
    if base is _INT_OR_WORD:
        if from_text:
            try:
                return int(text)
            except ValueError:
                return text[1:-1] if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"" else text
        if isinstance(value, (int, str)) and not isinstance(value, bool):
            return value
        raise bad
    if base is bool:
        if from_text:
            if text.lower() in _TRUE:
                return True
            if text.lower() in _FALSE:
                return False
            raise bad
        if isinstance(value, bool):
            return value
        raise bad
    if base is int:
        if from_text:
            try:
                return int(text)
            except ValueError:
                raise bad from None
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise bad
    if base is float:
        if from_text:
            try:
                return float(text)
            except ValueError:
                raise bad from None
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise bad
    if base is str:
        if from_text:
            return text[1:-1] if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"" else text
        if isinstance(value, str):
            return value
        raise bad
    if typing.get_origin(base) is tuple:
        return _coerce_range(key, value, from_text)
    raise ConfigError(f"{key}: settings of type {base!r} cannot be given here")


def _coerce_range(key: str, value, from_text: bool):
    """A range setting (``sim.pair_separation``): one number, or two as ``lo,hi``, ``lo-hi`` or
    ``[lo, hi]`` (text) or a TOML number or array; the dataclass checks the values."""
    bad = ConfigError(f"{key}: expected a number or a range lo,hi (two numbers), got {value!r}")
    if not from_text:
        items = value if isinstance(value, list) else [value]
        if not items or len(items) > 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                  for v in items):
            raise bad
        numbers = [float(v) for v in items]
    else:
        text = str(value).strip().strip("[]()").strip()
        splits = [text.split(",")] if "," in text else [[text]] + [
            [text[:i], text[i + 1:]] for i, c in enumerate(text) if c == "-" and 0 < i < len(text) - 1]
        for parts in splits:
            try:
                numbers = [float(p) for p in parts]
                break
            except ValueError:
                continue
        else:
            raise bad
        if not 1 <= len(numbers) <= 2:
            raise bad
    return numbers[0] if len(numbers) == 1 else tuple(numbers)


def parse_set(items) -> dict:
    """``["lsst.psf_fwhm=0.8", ...]`` (the ``--set`` arguments) -> {dotted key: typed value}."""
    out = {}
    for item in items or ():
        key, sep, text = str(item).partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"--set expects KEY=VALUE (e.g. lsst.psf_fwhm=0.8), got {item!r}")
        _, _, typ = _split(key)
        out[key] = _coerce(key, text, typ, from_text=True)
    return out


def parse_toml(text: str, source: str = "TOML") -> dict:
    """TOML text with tables [lsst] [euclid] [sim] [fit] -> {dotted key: typed value}."""
    try:
        import tomllib
    except ImportError:  # Python 3.10
        try:
            import tomli as tomllib
        except ImportError:
            raise ConfigError("reading a TOML configuration needs Python >= 3.11 (tomllib) or the "
                              "'tomli' package") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{source}: not valid TOML ({err})") from None
    out = {}
    for section, table in data.items():
        if section not in SECTIONS:
            raise ConfigError(f"{source}: unknown table [{section}] (tables: {', '.join(f'[{s}]' for s in SECTIONS)})")
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: {section} must be a table [{section}], got a value")
        for name, value in table.items():
            key = f"{section}.{name}"
            _, _, typ = _split(key)
            out[key] = _coerce(key, value, typ, from_text=False)
    return out


def load_toml(path) -> dict:
    """A TOML configuration file -> {dotted key: typed value}."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise ConfigError(f"cannot read the configuration file {path}: {err.strerror or err}") from None
    return parse_toml(text, source=str(path))


def _blame(err: ConfigError, section: str, given: dict) -> ConfigError:
    """A dataclass's refusal, re-raised naming the dotted key(s) it is about."""
    named = [f"{section}.{k}" for k in given if k in str(err)] or [f"{section}.{k}" for k in given]
    values = ", ".join(f"{k} = {given[k.partition('.')[2]]!r}" for k in named)
    return ConfigError(f"bad value {values}: {err}")


def _survey(base: Survey, section: str, given: dict) -> Survey:
    from shapecube.sim.depth import with_depth

    try:
        survey = dataclasses.replace(base, **given)
    except (ConfigError, TypeError, ValueError) as err:
        raise _blame(ConfigError(str(err)), section, given) from None
    if "zeta" in given:  # a zeta given directly wins over any depth definition
        return dataclasses.replace(survey, depth_definition="given")
    if given and survey.depth_definition != "given":
        try:
            return with_depth(survey, survey.depth_definition)
        except ConfigError as err:
            raise ConfigError(f"{section}.depth_definition = {survey.depth_definition!r}: {err}") from None
    return survey


def resolve(*layers: dict, base: tuple[SimConfig, FitConfig] | None = None) -> tuple[SimConfig, FitConfig]:
    """The effective ``(SimConfig, FitConfig)``: ``base`` (default: the dataclass defaults) with
    the flat ``{dotted key: value}`` layers applied in order (later wins)."""
    sim0, fit0 = base or (SimConfig(), FitConfig())
    merged = {}
    for layer in layers:
        for key, value in (layer or {}).items():
            _split(key)
            merged[key] = value
    given = {s: {} for s in SECTIONS}
    for key, value in merged.items():
        section, _, name = key.partition(".")
        given[section][name] = value
    lsst = _survey(sim0.lsst, "lsst", given["lsst"])
    euclid = _survey(sim0.euclid, "euclid", given["euclid"])
    try:
        sim = dataclasses.replace(sim0, lsst=lsst, euclid=euclid, **given["sim"])
    except ConfigError as err:
        raise _blame(err, "sim", given["sim"]) from None
    fit_given = dict(given["fit"])
    if "thin" not in fit_given and fit_given.get("nsteps", fit0.nsteps) < fit0.thin:
        fit_given["thin"] = fit_given["nsteps"]
    try:
        fit = dataclasses.replace(fit0, **fit_given)
    except ConfigError as err:
        raise _blame(err, "fit", fit_given) from None
    return sim, fit


def unflatten(flat: dict) -> dict:
    """{dotted key: value} -> {section: {field: value}} (sections in SECTIONS order)."""
    out = {s: {} for s in SECTIONS}
    for key, value in flat.items():
        section, _, name = key.partition(".")
        out.setdefault(section, {})[name] = value
    return {s: t for s, t in out.items() if t}


def flatten(sim: SimConfig | dict, fit: FitConfig | dict | None = None) -> dict:
    """The configuration as {dotted key: value}: from ``(SimConfig, FitConfig)`` (either may be
    None) or from a nested {section: {field: value}} dict."""
    if isinstance(sim, dict) and fit is None:
        return {f"{s}.{k}": v for s, table in sim.items() for k, v in table.items()}
    out = {}
    if sim is not None:
        d = sim.to_dict()
        for s in ("lsst", "euclid"):
            out.update({f"{s}.{k}": v for k, v in d.pop(s).items()})
        out.update({f"sim.{k}": v for k, v in d.items()})
    if fit is not None:
        out.update({f"fit.{k}": v for k, v in fit.to_dict().items()})
    return out


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # shortest round-tripping form, always with '.' or an exponent
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ConfigError(f"cannot write {v!r} as a TOML value")


def to_toml(sim: SimConfig, fit: FitConfig, header: str = "") -> str:
    """The effective configuration as TOML (tables [lsst] [euclid] [sim] [fit]).

    Unset (None) values are written as comments; so is a zeta derived from a depth definition
    (reading the file back derives it again, identically). :func:`load_toml` + :func:`resolve`
    of the text give back ``(sim, fit)`` exactly.
    """
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    nested = unflatten(flatten(sim, fit))
    for section in SECTIONS:
        lines += ["", f"[{section}]"]
        table = nested[section]
        for name, value in table.items():
            if value is None:
                lines.append(f"# {name} = (unset)")
            elif name == "zeta" and table.get("depth_definition", "given") != "given":
                lines.append(f"# zeta = {_toml_value(value)}  "
                             f"(derived from depth_definition = {json.dumps(table['depth_definition'])})")
            else:
                lines.append(f"{name} = {_toml_value(value)}")
    return "\n".join(lines).lstrip("\n") + "\n"


def diff(a: dict, b: dict) -> list[str]:
    """Dotted keys whose values differ between two flat configurations (a key missing from one
    side differs), in the order of ``a`` then ``b``."""
    out = [k for k in a if k not in b or a[k] != b[k]]
    return out + [k for k in b if k not in a]


def from_attrs(attrs: dict) -> tuple[SimConfig | None, FitConfig | None]:
    """The ``(SimConfig, FitConfig)`` recorded in a cube's or store's attrs (None where absent)."""
    sim = fit = None
    if attrs.get("simulation_config"):
        sim = SimConfig.from_dict(decode_setting(attrs, "simulation_config"))
    if attrs.get("fit_config"):
        fit = FitConfig.from_dict(decode_setting(attrs, "fit_config"))
    return sim, fit


def _flat_of(name: str, text) -> dict:
    d = json.loads(text)
    if name == "simulation_config":
        return flatten(SimConfig.from_dict(d), None)
    return flatten(None, FitConfig.from_dict(d))


def attrs_diff(a: dict, b: dict, names) -> list[str]:
    """What differs between two run identities (attrs dicts) over ``names``: the attribute name,
    or for ``simulation_config`` / ``fit_config`` the dotted setting keys that differ (records
    are compared as configurations, so a record missing a newer field still matches)."""
    out = []
    for name in names:
        if a.get(name) == b.get(name):
            continue
        if name in ("simulation_config", "fit_config") and a.get(name) and b.get(name):
            try:
                out += diff(_flat_of(name, a[name]), _flat_of(name, b[name]))
                continue
            except (ValueError, TypeError, KeyError, ConfigError):
                pass
        out.append(name)
    return out
