"""Validating a raw scene dict: every section and key against :data:`SCHEMA` (defaults filled
in), the tissue source, contradictions between keys, settings of effects that are not enabled,
and which ``--set`` an error is to be blamed on. Reading the TOML file itself: :func:`_read_toml`.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from .schema import (
    _START_CHECKS,
    DEFAULT_EFFECTS,
    EFFECT_SECTIONS,
    ENERGY_EFFECTS,
    FREE_SECTIONS,
    OTHER_FILES,
    REQUIRED,
    SCHEMA,
    START_PARAMS,
    TISSUE_SOURCES,
    TOP_LEVEL_KEYS,
    Key,
    SceneError,
    _kind_name,
    _suggest,
    check_value,
)


def _flatten_overrides(overrides: dict) -> dict:
    """Accept ``{"run.steps": 5}``, ``{"run__steps": 5}`` and ``{"run": {"steps": 5}}``."""
    flat = {}
    for k, v in overrides.items():
        k = k.replace("__", ".")
        if "." not in k and isinstance(v, dict):
            for kk, vv in v.items():
                flat[f"{k}.{kk}"] = vv
        else:
            flat[k] = v
    return flat


def _read_toml(path: Path) -> dict:
    if not path.exists():
        raise SceneError(path, None, "no such scene file")
    if path.is_dir():
        raise SceneError(path, None, "is a directory, not a scene file")
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(path, None, f"not valid TOML: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SceneError(path, None, f"cannot read: {e}") from None


def _blame_set(e: SceneError, from_set: set, file_raw: dict) -> str | None:
    """The ``--set`` key an error is about (its key, or the section it introduced), or None."""
    if not e.key or e.key.startswith("--set") or not from_set:
        return None
    if e.key in from_set:
        return e.key
    for k in sorted(from_set):
        sec = k.split(".")[0]
        if e.key == sec and sec not in file_raw:
            return k
    return None


def _check_enabled(file, file_raw: dict, flat: dict, data: dict) -> None:
    """Settings of an effect that is not enabled are an error (see the module docstring)."""
    enabled = data["effects"]["enabled"]

    def off(sec):
        need = EFFECT_SECTIONS.get(sec)
        return need is not None and not any(e in enabled for e in need)

    def hint(sec):
        need = EFFECT_SECTIONS[sec]
        names = " or ".join(repr(e) for e in need)
        return (f"effect {names} is not enabled (effects.enabled = {enabled}), so this would do "
                f"nothing; add {'one' if len(need) > 1 else 'it'} to effects.enabled")

    for k in flat:
        sec = k.split(".")[0]
        if off(sec):
            raise SceneError(file, k, hint(sec))
    if "effects.enabled" in flat:  # switching an effect off leaves its section unused
        return
    for sec in file_raw:
        if off(sec) and isinstance(file_raw[sec], dict) and file_raw[sec]:
            raise SceneError(file, sec, f"[{sec}] is given but {hint(sec)}, or remove [{sec}]")


def resolve(raw: dict, file, base: Path) -> dict:
    """Validate every section and key of a raw scene dict; return it with defaults filled in."""
    allowed_sections = set(SCHEMA) | set(FREE_SECTIONS) | {"tissue"}
    other = next((k for k in raw if k in OTHER_FILES), None)
    if other is not None:
        kind, cmd = OTHER_FILES[other]
        raise SceneError(file, None, f"this is a {kind} file, not a scene (it has a [{other}] "
                         f"section); run it with: jaxleaf {cmd} {file}")
    for k, v in raw.items():
        if k in TOP_LEVEL_KEYS:
            if not isinstance(v, str):
                raise SceneError(file, k, f"expected a string, got {_kind_name(v)}")
            continue
        if k not in allowed_sections:
            raise SceneError(file, k, f"unknown section; {_suggest(k, allowed_sections)}")
        if not isinstance(v, dict):
            raise SceneError(file, k, f"expected a table [{k}], got {_kind_name(v)}")
    data: dict = {k: raw[k] for k in TOP_LEVEL_KEYS if k in raw}
    data["tissue"] = _resolve_tissue(raw.get("tissue", {}), file, base)
    effects = check_value(file, "effects.enabled", SCHEMA["effects"]["enabled"],
                          raw.get("effects", {}).get("enabled", DEFAULT_EFFECTS))
    enabled = set(effects)
    for sec, keys in SCHEMA.items():
        given = raw.get(sec, {})
        for k in given:
            if k not in keys:
                raise SceneError(file, f"{sec}.{k}", f"unknown key; {_suggest(k, keys)}")
        out = {}
        for k, spec in keys.items():
            if k in given:
                out[k] = check_value(file, f"{sec}.{k}", spec, given[k])
            elif spec.default is REQUIRED:
                if sec in enabled:  # cell_length / chemistry need these when switched on
                    raise SceneError(file, f"{sec}.{k}",
                                     f"required when effect {sec!r} is enabled ({spec.kind})")
            elif spec.default is not None:
                out[k] = list(spec.default) if isinstance(spec.default, list) else spec.default
        data[sec] = out
    effects = _resolve_compatibility_level(file, raw, data, effects)
    data["effects"]["enabled"] = effects
    data["model"] = dict(raw.get("model", {}))
    # Contradictions between keys.
    m = data["mechanics"]
    if "wall_springs" in effects and "wall_elements" in effects:
        raise SceneError(file, "effects.enabled",
                         "\"wall_springs\" and \"wall_elements\" together count the wall springs "
                         "twice; \"wall_elements\" holds the classic springs of elements without "
                         "a stiffness: enable one of them")
    if m["element_rule"] != "per_element" and "wall_elements" not in effects:
        raise SceneError(file, "mechanics.element_rule",
                         f"{m['element_rule']!r} needs effect \"wall_elements\" (the rule says "
                         "where its element formula applies); enable it or drop the key")
    if m["min_sweeps"] > m["max_sweeps"]:
        raise SceneError(file, "mechanics.min_sweeps",
                         f"({m['min_sweeps']}) must not exceed mechanics.max_sweeps "
                         f"({m['max_sweeps']})")
    if data["model"] and "chemistry" not in enabled and "chemistry" not in raw:
        raise SceneError(file, "model", "model parameters given without a [chemistry] section; "
                         "add [chemistry] model = \"...\" and enable effect \"chemistry\"")
    return data


_SPRINGS = ("wall_springs", "wall_elements")
_PARAMS_CACHE: dict = {}


def _leafml_parameters(file, path: str) -> dict:
    """The ``<parameter>`` block of the tissue's LeafML file (errors: one SceneError line),
    read once per file version (a screen loads its scene once per member)."""
    from ..io.leafml import read_leafml_parameters

    try:
        st = Path(path).stat()
        key = (str(path), st.st_size, st.st_mtime_ns)
    except OSError:
        key = None
    if key is None or key not in _PARAMS_CACHE:
        try:
            params = read_leafml_parameters(path)
        except ValueError as e:  # LeafMLError
            raise SceneError(file, "tissue.leafml", str(e).splitlines()[0]) from None
        if key is None:
            return params
        if len(_PARAMS_CACHE) >= 8:
            _PARAMS_CACHE.clear()
        _PARAMS_CACHE[key] = params
    return dict(_PARAMS_CACHE[key])


def _resolve_compatibility_level(file, raw: dict, data: dict, effects: list) -> list:
    """``effects.enabled`` with the wall-spring term ``mechanics.compatibility_level`` decides.

    VirtualLeaf2021's level (src/GUI/mesh.h): with the ``WALL_STIFFNESS_HAMILTONIAN`` bit the
    ``wall_elements`` term, else ``wall_springs`` (:func:`jaxleaf.io.leafml.mechanics_terms`);
    ``"file"`` takes the ``[tissue] leafml`` file's ``<par name="compatibility_level">``, or
    VirtualLeaf's default 0xFFFF where the file has none (``Parameter::Parameter``,
    src/Library/parameter.cpp). The term replaces ``wall_springs`` in the default effects;
    in a given ``effects.enabled`` it is added, and naming the other spring term is a
    conflict (one SceneError line). A level that asks for VirtualLeaf2021's wall sliding
    warns once, naming the file the level came from. No key: ``effects`` unchanged.
    """
    level = data["mechanics"].get("compatibility_level")
    if level is None:
        return effects
    from ..io.leafml import compatibility_level, mechanics_terms

    key = "mechanics.compatibility_level"
    if level == "file":
        if "leafml" not in data["tissue"]:
            src = next(iter(data["tissue"]))
            raise SceneError(file, key, f"\"file\" takes the level from the tissue's LeafML "
                             f"file, but the tissue is tissue.{src}; give tissue.leafml or an "
                             "integer level (0 classic, 65535 VirtualLeaf2021's default)")
        path = data["tissue"]["leafml"]
        value, source = compatibility_level(_leafml_parameters(file, path)), Path(path).name
        said = f" ({source}'s level {value})"
    else:
        value, source, said = level, file, ""
    spring = mechanics_terms({"compatibility_level": value}, warn=False)[1]
    other = _SPRINGS[1 - _SPRINGS.index(spring)]
    given = "enabled" in raw.get("effects", {})
    if not given:  # the default effects: the level's term in place of the classic springs
        out = [spring if e == "wall_springs" else e for e in effects]
    elif other in effects:
        raise SceneError(file, "effects.enabled",
                         f"names {other!r}, but {key} = {level!r}{said} gives {spring!r}; "
                         f"name {spring!r} or neither spring term, or drop {key}")
    elif not any(e in effects for e in ENERGY_EFFECTS):
        raise SceneError(file, key, f"decides the wall-spring term ({spring!r}), but "
                         f"effects.enabled = {effects} has no mechanics term; add \"area\" "
                         "(and the spring term) to effects.enabled, or drop the key")
    else:
        out = effects if spring in effects else effects + [spring]
    mechanics_terms({"compatibility_level": value}, source=source)  # the sliding warning, once
    return out


def _resolve_tissue(t: dict, file, base: Path) -> dict:
    for k in t:
        if k not in TISSUE_SOURCES and not any(k in p for p in START_PARAMS.values()):
            allowed = set(TISSUE_SOURCES).union(*START_PARAMS.values())
            raise SceneError(file, f"tissue.{k}", f"unknown key; {_suggest(k, allowed)}")
    sources = [k for k in TISSUE_SOURCES if k in t]
    if len(sources) > 1:
        raise SceneError(file, f"tissue.{sources[1]}",
                         f"conflicts with tissue.{sources[0]}: give exactly one of "
                         + ", ".join(TISSUE_SOURCES))
    src = sources[0] if sources else "start"
    if src == "start":
        start = t.get("start", "one_cell")
        if not isinstance(start, str):
            raise SceneError(file, "tissue.start", f"expected a string, got {_kind_name(start)}")
        if start not in START_PARAMS:
            raise SceneError(file, "tissue.start",
                             f"unknown start {start!r}; {_suggest(start, START_PARAMS)} "
                             "(or tissue.snapshot / tissue.leafml)")
        params = START_PARAMS[start]
        out = {"start": start}
        for k in t:
            if k == "start":
                continue
            if k not in params:
                raise SceneError(file, f"tissue.{k}",
                                 f"not a parameter of start = {start!r}; allowed: "
                                 + ", ".join(params))
        for k, default in params.items():
            kind, lo, _ = _START_CHECKS[k]
            spec = Key(kind, default, lo=lo, lo_open=(kind == "float"))
            out[k] = check_value(file, f"tissue.{k}", spec, t.get(k, default))
        return out
    v = t[src]
    if not isinstance(v, str) or not v:
        raise SceneError(file, f"tissue.{src}", f"expected a file path string, got {v!r}")
    extra = [k for k in t if k != src]
    if extra:
        raise SceneError(file, f"tissue.{extra[0]}",
                         f"size parameters apply to tissue.start only, not tissue.{src}")
    p = Path(v).expanduser()
    p = p if p.is_absolute() else (base / p)
    if not p.is_file():
        raise SceneError(file, f"tissue.{src}", f"no such file: {p}")
    return {src: str(p.resolve())}

