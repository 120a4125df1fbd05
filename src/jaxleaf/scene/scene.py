"""Scene files: a TOML description of a run (initial tissue, effects, parameters, run length).

A scene is read with :func:`load_scene`, validated completely (every key, type and range, the
contradictions between sections) and its tissue is built *before* anything is written, so a bad
scene never leaves a half-written output directory. Every problem raises :class:`SceneError`,
whose message is one line ``<file>: <section.key>: <what is wrong and what is allowed>``.

Layout (VirtualLeaf parameter names and defaults where they exist)::

    description = "free text"            # optional

    [tissue]                             # exactly one source; default start = "one_cell"
    start = "one_cell"                   # "one_cell" (n, radius)
                                         # | "grid" (nx, ny, size, sub) | "hex" (nx, ny, radius)
                                         # | "rectangle" (width, height, nx, ny)
    # snapshot = "frames/000100.npz"     # or a jaxleaf snapshot (path relative to the scene file)
    # leafml = "leaf.xml"                # or a VirtualLeaf LeafML file

    [effects]                            # what is simulated; an effect not listed is not compiled
    enabled = ["area", "wall_springs", "growth", "division", "yielding"]
                                         # also "cell_length", "chemistry", and
                                         # "wall_elements" in place of "wall_springs"

    [mechanics]                          # energy terms and Metropolis relaxation
    lambda_area = 1.0                    # lambda_A (VirtualLeaf fixes it to 1)
    lambda_length = 100.0                # lambda_M, wall springs
    edge_rest_length = 3.09017           # L_T
    rel_perimeter_stiffness = 2.0        # w_e of margin elements (Fig. 2A: 2, Fig. 2B: 1)
    elastic_modulus = 50.0               # effect "wall_elements" (VirtualLeaf2021)
    elastic_limit = 1.15                 # effect "wall_elements": plastic above limit * base
    element_rule = "per_element"         # effect "wall_elements": "per_element" (an energy) |
                                         # "virtualleaf_corner" (VirtualLeaf2021's per-corner dH)
    # compatibility_level = 65535        # optional: VirtualLeaf2021's level picks the spring
                                         # term (0: "wall_springs"; bit 1: "wall_elements"), or
                                         # "file": the tissue.leafml file's (65535 if unset)
    T = 1.0
    mc_stepsize = 0.4
    energy_threshold = 1000.0
    criterion = "virtualleaf"            # "virtualleaf" | "per_node" | "fixed"
    proposal = "square"                  # "square" (VirtualLeaf) | "disk" (the paper)
    max_sweeps = 1000
    min_sweeps = 1
    check_simple = true

    [growth]                             # effects "growth" and "division" (ConstantGrowth)
    cell_expansion_rate = 5.0            # A_T += rate per step
    rel_cell_div_threshold = 2.0         # divide when a > threshold * base_area

    [topology]                           # effects "division" and "yielding"
    yielding_threshold = 4.0             # split elements longer than threshold * L_T
    collapse_node_threshold = 0.05

    [cell_length]                        # effect "cell_length": both keys required
    target_length = 60.0                 # E, set on every cell of the initial tissue
    lambda_celllength = 50.0             # lambda_E

    [chemistry]                          # effect "chemistry" -> jaxleaf.chemistry.solver.Chemistry
    model = "tutorial2"                  # a name in jaxleaf.models.MODELS (required)
    rd_dt = 1.0                          # optional; rtol, atol, solver, max_steps, convention too
    [model]                              # free-form model parameters -> Model.from_params(dict)

    [run]
    steps = 100
    max_cells = 0                        # stop once the tissue has this many cells (0: no limit)
    save_every = 10                      # a snapshot + picture every N steps (and the last one)
    seed = 0
    dtype = "float64"                    # or "float32"

    [output]                             # pictures and movie
    color_by = "area"                    # a cell field, a chemical, "cell_type", "none", ...
    walls_by = ""                        # a wall chemical (transporter), e.g. "PIN"; "" = none
    pictures = true
    movie = true
    fps = 10
    dpi = 100
    scale = "linear"                     # or "log" (colour scale of the cells)
    color_range = "run"                  # one scale for every frame, or "frame": each its own
    vmin = 0.0                           # ends of the colour scale (default: the values')
    vmax = 1.0
    vmax_quantile = 1.0                  # cap the scale at this quantile of the values
    cmap = "viridis"                     # a matplotlib colour map
    overlay = ""                         # "source_polar_file": Fig. 4's channel as a line

``mechanics.compatibility_level`` (VirtualLeaf2021's ``compatibility_level``, src/GUI/mesh.h)
decides the wall-spring term: a level with the ``WALL_STIFFNESS_HAMILTONIAN`` bit (1) gives
"wall_elements" (with ``elastic_modulus`` 50 and ``elastic_limit`` 1.15, VirtualLeaf's defaults,
unless the scene sets them), any other level (0: classic) "wall_springs"; ``"file"`` takes the
``tissue.leafml`` file's ``<par name="compatibility_level">``, VirtualLeaf's default 65535 when
the file has none. The term replaces "wall_springs" in the default effects and is added to a
given ``effects.enabled``, which must not name the other spring term (an error), and needs a
mechanics term there. Levels with either of the two low bits (1, 2, 3, 65535, ...) also ask for
VirtualLeaf2021's wall sliding, which jaxleaf does not have: one warning names the file the level
came from (docs/wall_sliding.md). No other ``<par>`` of a LeafML file is taken (``T``,
``lambda_length``, ``elastic_modulus``, ... come from the scene or its defaults), as without the
key; VirtualLeaf2021 itself does not read ``elastic_modulus`` from a file either
(``Parameter::AssignValToPar``, src/Library/parameter.cpp, has no branch for it). Without the
key, ``effects.enabled`` alone decides, as before.

Settings of an effect that is not enabled would do nothing, so they are an error: a section of
the file for such an effect (``[chemistry]``/``[model]``: "chemistry"; ``[cell_length]``;
``[growth]``: "growth" or "division"; ``[topology]``: "division" or "yielding"; ``[mechanics]``:
"area", "wall_springs" or "cell_length"), and any override (``--set``) of a key in one. The one
exception: when ``effects.enabled`` itself is overridden, the file's sections of the effects it
switches off are validated but unused (an effect is switched off with ``--set
effects.enabled=[...]`` without editing its section away).

``--set`` values are blamed on ``--set section.key`` in error messages, and a file path given with
``--set`` (``tissue.snapshot``, ``tissue.leafml``) is relative to the working directory; paths in
the file (and keyword overrides of :func:`load_scene`) are relative to the file's folder.

The code: :mod:`~jaxleaf.scene.schema` (keys, value checks, ``--set``),
:mod:`~jaxleaf.scene.resolve` (validating a whole file), :mod:`~jaxleaf.scene.build` (the
tissue, the chemistry, checks against the tissue), :mod:`~jaxleaf.scene.toml_writer`; this
module holds :class:`Scene` and :func:`load_scene`, and re-exports the others' names (the
historical import path: ``from jaxleaf.scene.scene import SCHEMA`` keeps working).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from ..tissue.tissue import Tissue
from .build import _LEAFML_CACHE as _LEAFML_CACHE
from .build import _apply_initial_conditions as _apply_initial_conditions
from .build import _build_chemistry as _build_chemistry
from .build import _build_model as _build_model
from .build import _check_against_tissue as _check_against_tissue
from .build import _read_leafml_cached as _read_leafml_cached
from .build import build_tissue as build_tissue
from .resolve import _blame_set as _blame_set
from .resolve import _check_enabled as _check_enabled
from .resolve import _flatten_overrides as _flatten_overrides
from .resolve import _read_toml as _read_toml
from .resolve import _resolve_tissue as _resolve_tissue
from .resolve import resolve as resolve
from .schema import _START_CHECKS as _START_CHECKS
from .schema import DEFAULT_EFFECTS as DEFAULT_EFFECTS
from .schema import EFFECT_SECTIONS as EFFECT_SECTIONS
from .schema import EFFECTS as EFFECTS
from .schema import ENERGY_EFFECTS as ENERGY_EFFECTS
from .schema import FREE_SECTIONS as FREE_SECTIONS
from .schema import OTHER_FILES as OTHER_FILES
from .schema import PATH_KEYS as PATH_KEYS
from .schema import REQUIRED as REQUIRED
from .schema import SCHEMA as SCHEMA
from .schema import START_PARAMS as START_PARAMS
from .schema import TISSUE_SOURCES as TISSUE_SOURCES
from .schema import TOP_LEVEL_KEYS as TOP_LEVEL_KEYS
from .schema import Key as Key
from .schema import SceneError as SceneError
from .schema import _kind_name as _kind_name
from .schema import _suggest as _suggest
from .schema import apply_overrides as apply_overrides
from .schema import check_value as check_value
from .schema import parse_set as parse_set
from .schema import parse_value as parse_value
from .toml_writer import _toml_key as _toml_key
from .toml_writer import _toml_str as _toml_str
from .toml_writer import _toml_value as _toml_value
from .toml_writer import dumps_toml as dumps_toml

# ----------------------------------------------------------------------------- the scene


@dataclasses.dataclass
class Scene:
    """A validated scene: the resolved settings (defaults filled in) and the initial tissue.

    Attributes:
        path: the scene file (or ``"<dict>"``).
        data: resolved settings, ``data[section][key]``; free-form ``data["model"]``.
        tissue: the initial :class:`Tissue` (a fresh copy is simulated by :meth:`simulation`).
        effects: the enabled effects (tuple, in :data:`EFFECTS` order).
    """

    path: str
    data: dict
    tissue: Tissue
    effects: tuple

    # -- convenience accessors
    def __getitem__(self, section: str) -> dict:
        return self.data[section]

    @property
    def steps(self) -> int:
        return self.data["run"]["steps"]

    @property
    def max_cells(self) -> int | None:
        return self.data["run"]["max_cells"] or None

    @property
    def seed(self) -> int:
        return self.data["run"]["seed"]

    def enabled(self, effect: str) -> bool:
        return effect in self.effects

    def to_toml(self) -> str:
        """The resolved scene as TOML (every default written out; re-loadable)."""
        return dumps_toml(self.data)

    # -- building the engine objects (only what the effects need)
    def mech_params(self):
        from ..mechanics.energy import MechParams

        m = self.data["mechanics"]
        return MechParams(
            lambda_area=m["lambda_area"], lambda_length=m["lambda_length"],
            edge_rest_length=m["edge_rest_length"],
            rel_perimeter_stiffness=m["rel_perimeter_stiffness"], T=m["T"],
            mc_stepsize=m["mc_stepsize"], energy_threshold=m["energy_threshold"],
            elastic_modulus=m["elastic_modulus"], elastic_limit=m["elastic_limit"],
        )

    def mechanics_options(self):
        """:class:`MechanicsOptions` with the enabled energy terms, or ``None`` (no relaxation)."""
        from ..mechanics.simulate import MechanicsOptions

        terms = tuple(e for e in ENERGY_EFFECTS if e in self.effects)
        if not terms:
            return None
        m = self.data["mechanics"]
        return MechanicsOptions(terms=terms, criterion=m["criterion"], proposal=m["proposal"],
                                max_sweeps=m["max_sweeps"], min_sweeps=m["min_sweeps"],
                                check_simple=m["check_simple"],
                                element_rule=m["element_rule"])

    def topology_options(self):
        from ..mechanics.simulate import TopologyOptions

        div, yld = self.enabled("division"), self.enabled("yielding")
        if not (div or yld):
            return None
        tp = self.data["topology"]
        return TopologyOptions(division=div, yielding=yld,
                               yielding_threshold=tp["yielding_threshold"],
                               collapse_node_threshold=tp["collapse_node_threshold"])

    def growth_rule(self) -> str | None:
        """``"constant"``, ``"model"`` or ``None`` (neither growth nor division enabled).

        ``growth.rule = "auto"`` picks the chemistry model's housekeeping when the ``chemistry``
        effect is on (the model decides growth and division, e.g. morphogen thresholds), and
        :class:`ConstantGrowth` otherwise.
        """
        if not (self.enabled("growth") or self.enabled("division")):
            return None
        rule = self.data["growth"]["rule"]
        if rule == "auto":
            rule = "model" if self.enabled("chemistry") else "constant"
        return rule

    def housekeeping(self, chemistry=None):
        """The growth/division rule, or ``None`` when neither effect is on.

        ``constant``: :class:`ConstantGrowth` with ``growth``/``division`` switched as enabled;
        ``model``: the chemistry model's own rule (``chemistry.housekeeping``); then disabling
        "division" still stops divisions (the topology step skips them).
        """
        rule = self.growth_rule()
        if rule is None:
            return None
        if rule == "model":
            chemistry = chemistry if chemistry is not None else self.chemistry()
            return chemistry.housekeeping
        from ..mechanics.growth import ConstantGrowth

        g = self.data["growth"]
        return ConstantGrowth(cell_expansion_rate=g["cell_expansion_rate"],
                              rel_cell_div_threshold=g["rel_cell_div_threshold"],
                              growth=self.enabled("growth"), division=self.enabled("division"))

    def chemistry(self, tissue: Tissue | None = None):
        """A fresh :class:`jaxleaf.chemistry.solver.Chemistry` of the scene's model, or ``None``.

        Imported only here, only when the ``chemistry`` effect is enabled: a mechanics-only scene
        never imports or builds an ODE solve. ``tissue`` (already carrying the model's initial
        conditions, see :attr:`tissue`) is bound to it.
        """
        if not self.enabled("chemistry"):
            return None
        chem = _build_chemistry(self.path, self.data)
        if tissue is not None:
            chem.bind(tissue)
        return chem

    def initial_tissue(self) -> Tissue:
        """A fresh copy of the initial tissue (scene settings and initial conditions applied)."""
        t = self.tissue.copy()
        t.touch(edges=True)
        return t

    def simulation(self, tissue: Tissue | None = None):
        """Build the :class:`jaxleaf.mechanics.simulate.Simulation` (only the enabled effects)."""
        import jax.numpy as jnp

        from ..mechanics.simulate import Simulation
        from ..precision import require_x64

        dtype = jnp.float32 if self.data["run"]["dtype"] == "float32" else jnp.float64
        # before the model's parameter arrays are made (they would be float32)
        require_x64(f"{self.path or 'the scene'} (run.dtype = \"float64\")", dtype)
        tissue = self.initial_tissue() if tissue is None else tissue
        chem = self.chemistry(tissue)
        return Simulation(
            tissue,
            params=self.mech_params(),
            mechanics=self.mechanics_options(),
            topology=self.topology_options(),
            housekeeping=self.housekeeping(chem),
            chemistry=chem,
            seed=self.seed,
            dtype=dtype,
        )


# ----------------------------------------------------------------------------- loading


def load_scene(path, sets: list | tuple = (), **overrides) -> Scene:
    """Read, validate and resolve a scene file, and build its initial tissue.

    Args:
        path: a TOML scene file, or a dict with the same layout (``path`` is then ``"<dict>"``).
        sets: ``"section.key=value"`` strings (the CLI's ``--set``; values parsed as TOML).
        **overrides: ``run__steps=5`` or ``run={"steps": 5}`` (or ``**{"run.steps": 5}``),
            applied after ``sets``.
    Raises:
        SceneError: one line naming the file, the key and what is allowed.
    """
    if isinstance(path, dict):
        file, raw, base = "<dict>", path, Path.cwd()
    else:
        p = Path(path)
        file, raw, base = str(p), _read_toml(p), p.resolve().parent
    flat, from_set = {}, set()
    for item in sets:
        try:
            k, v = parse_set(item)
        except ValueError as e:
            raise SceneError(file, None, str(e)) from None
        if k in PATH_KEYS and isinstance(v, str) and v:  # typed here: relative to the cwd
            q = Path(v).expanduser()
            v = str(q if q.is_absolute() else Path.cwd() / q)
        flat[k] = v
        from_set.add(k)
    kw = _flatten_overrides(overrides)
    flat.update(kw)
    from_set -= set(kw)
    try:
        file_raw = raw
        raw = apply_overrides(raw, flat, file)
        data = resolve(raw, file, base)
        _check_enabled(file, file_raw, flat, data)
        tissue = build_tissue(data, file, base)
        scene = Scene(path=file, data=data, tissue=tissue, effects=tuple(
            e for e in EFFECTS if e in data["effects"]["enabled"]))
        _check_against_tissue(scene)
    except SceneError as e:
        k = _blame_set(e, from_set, file_raw)
        if k is None:
            raise
        raise SceneError(e.file, f"--set {k}", e.message) from None
    return scene

