"""Shared pieces of jaxleaf's LeafML reader and writer (:mod:`jaxleaf.io.leafml`): VirtualLeaf's
names, the error type, number formatting and the parsing helpers that turn every bad value into one
line naming the file and element."""

from __future__ import annotations

import gzip
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ..errors import LeafMLError as LeafMLError

#: VirtualLeaf's cell boundary types (the cell attribute ``boundary``).
BOUNDARY_TYPES = ("None", "NoFlux", "SourceSink", "SAM")

#: Every parameter name of VirtualLeaf 1.0 and VirtualLeaf2021 (the union over the shipped files),
#: plus ``edge_rest_length`` (the ``<nodes target_length>`` attribute). jaxleaf uses these names.
KNOWN_PARAMETERS = frozenset(
    """D Pi_tot T alignment_lambda arrowcolor arrowsize aux1decay aux1decaymeso aux1prod
    aux1prodmeso aux1transport aux_breakdown aux_cons auxin_dependent_growth b1 b2 b3 b4 bend_lambda
    betaD betaN betaR c c0 cell_div_expansion_rate cell_expansion_rate cell_outline_color
    cellnumsize collapse_node_threshold compatibility_level constituous_expansion_limit copy_wall d
    datadir dir1 dir2 dt e elastic_modulus energy_threshold eps export_fn_prefix export_interval f
    gamma gammaD gammaN gammaR i1 i2 i3 i4 i5 initval k k1 k2 k2van3 ka kap kaux1 kc km kr krs kt
    lambda_celllength lambda_length leaf_tip_source maxt mc_cell_stepsize mc_stepsize
    morphogen_div_threshold morphogen_expansion_threshold movie mu nit node_mag nodenumsize nu
    ode_accuracy outlinewidth pin_breakdown pin_breakdown_internal pin_prod pin_prod_in_epidermis
    potential_slide_angle r rd_dt rel_cell_div_threshold rel_perimeter_stiffness resize_stride rho0
    rho1 rseed s1 s2 s3 sam_auxin sam_auxin_breakdown sam_efflux source storage_stride
    target_length tau textcolor transport van3autokat van3prod van3sat vessel_expansion_rate
    vessel_inh_level xml_storage_stride yielding_threshold edge_rest_length""".split()
)
# Integer-typed VirtualLeaf parameters (VirtualLeaf parses these with toInt: never write "1.0").
_INT_PARAMETERS = frozenset(
    "arrowsize cellnumsize nodenumsize outlinewidth resize_stride export_interval storage_stride "
    "xml_storage_stride nit rseed constituous_expansion_limit i1 i2 i3 i4 i5 "
    "compatibility_level".split()
)

_BOOL = {"true": True, "false": False, "1": True, "0": False, "yes": True, "no": False}
_CELL_FLOAT = {"target_area": "target_area", "target_length": "target_length",
               "lambda_celllength": "lambda_length", "stiffness": "stiffness"}
_CELL_FLAG = ("fixed", "pin_fixed", "dead", "source")
_CELL_INT = ("div_counter", "cell_type")
_CELL_DERIVED = ("index", "area", "at_boundary", "boundary")  # boundary handled apart
# VirtualLeaf's attribute order on <cell> (its writer's order), for files that look native.
_CELL_ATTR_ORDER = ("index", "area", "target_area", "target_length", "lambda_celllength",
                    "stiffness", "fixed", "pin_fixed", "at_boundary", "dead", "source", "boundary",
                    "div_counter", "cell_type")


def _fmt(x) -> str:
    """Shortest text that reads back to the same float; integral values without '.0'."""
    x = float(x)
    return str(int(x)) if x.is_integer() and abs(x) < 1e15 else repr(x)


class _Reader:
    """Parsing helpers that turn every bad value into one LeafMLError line naming the element."""

    def __init__(self, path):
        self.name = str(path)

    def err(self, msg) -> LeafMLError:
        return LeafMLError(f"{self.name}: {msg}")

    def _parse(self, el, attr, what, default, parse, kind):
        s = el.get(attr)
        if s is None:
            if default is None:
                raise self.err(f"{what} has no {attr!r} attribute")
            return default
        try:
            return parse(s)
        except ValueError:
            raise self.err(f"{what}: {attr}={s!r} is not {kind}") from None

    def float(self, el, attr, what, default=None):
        v = self._parse(el, attr, what, default, float, "a number")
        if not np.isfinite(v):
            raise self.err(f"{what}: {attr}={el.get(attr)!r} is not finite")
        return v

    def int(self, el, attr, what, default=None):
        return self._parse(el, attr, what, default, int, "an integer")

    def bool(self, el, attr, what, default=False):
        s = el.get(attr)
        if s is None:
            return default
        if s.strip().lower() not in _BOOL:
            raise self.err(f"{what}: {attr}={s!r} is not a boolean (true/false)")
        return _BOOL[s.strip().lower()]

    def vals(self, el, what) -> list:
        if el is None:
            return []
        return [self.float(v, "v", f"{what} value {i}") for i, v in enumerate(el.findall("val"))]

    def ref(self, el, attr, what, n, kind, lo=0):
        i = self.int(el, attr, what)
        if not lo <= i < n:
            raise self.err(f"{what} refers to {kind} {i}, which does not exist ({lo}..{n - 1})")
        return i


def _parse_root(path: Path, r: _Reader) -> ET.Element:
    try:
        data = path.read_bytes()
    except OSError as e:
        raise r.err(f"cannot read ({e.strerror or e})") from None
    if data[:2] == b"\x1f\x8b":  # gzip magic: VirtualLeaf (libxml2) reads these transparently
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError) as e:
            raise r.err(f"corrupt gzip data ({e})") from None
    try:
        root = ET.fromstring(data)
    except ET.ParseError as e:
        raise r.err(f"malformed XML ({e})") from None
    if root.tag.startswith("{") and root.tag.endswith("}leaf"):
        # VirtualLeaf's schema example (data/leaves/vleaf.xml: <leaf xmlns="vl">) puts every
        # element in a default namespace; VirtualLeaf matches tag names as written
        # (src/GUI/qtxmlwrite.cpp Mesh::XMLRead: root.tagName() == "leaf"), so read the local
        # names.
        for el in root.iter():
            if isinstance(el.tag, str) and el.tag.startswith("{"):
                el.tag = el.tag.split("}", 1)[1]
    if root.tag != "leaf":
        raise r.err(f"root element is <{root.tag}>, not <leaf> (not a LeafML file)")
    return root


def _par_value(name: str, s: str):
    if s.strip().lower() in ("true", "false"):
        return s.strip().lower() == "true"
    try:
        return int(s) if name in _INT_PARAMETERS else float(s)
    except ValueError:
        try:
            return float(s)
        except ValueError:
            return s


def _read_params(root, r: _Reader) -> dict:
    params = {}
    for blk in root.findall("parameter"):
        for i, p in enumerate(blk.findall("par")):
            name = p.get("name")
            if name is None:
                raise r.err(f"<par> number {i} has no 'name' attribute")
            if p.get("val") is not None:
                params[name] = _par_value(name, p.get("val"))
            else:
                va = p.find("valarray")
                params[name] = r.vals(va, f"parameter {name!r}")
    return params



def _cyclic_subsequence(a: list, b: list) -> bool:
    """``b`` is ``a`` (a cycle) with some entries left out, in the same cyclic order."""
    if not b:
        return True
    try:
        i = a.index(b[0])
    except ValueError:
        return False
    rot = a[i:] + a[:i]
    it = iter(rot)
    return all(x in it for x in b)


def _cyclic_equal(a: list, b: list) -> bool:
    if len(a) != len(b) or not a:
        return len(a) == len(b)
    try:
        i = a.index(b[0])
    except ValueError:
        return False
    return a[i:] + a[:i] == b

