"""The packed state as graph and data (issue #18, item 1): the topology is a :class:`Graph` that
only a repack changes, the dynamic arrays a :class:`Data`; the chemistry stage is a pure function
of (model, graph, data) and the dilution reference areas travel in the data and the tissue (not
in the Chemistry object)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxleaf as jl
from jaxleaf.chemistry.solver import Chemistry, ChemistryError, chemistry_stage
from jaxleaf.mechanics.geometry import cell_areas
from jaxleaf.mechanics.topology import divide_cell, split_reference_areas
from jaxleaf.models import Diffusion
from jaxleaf.tissue.packing import Data, Graph, TissueState, pack, unpack_into

jl.enable_x64()


def test_pack_splits_every_array_into_graph_or_data():
    t = jl.hex_tissue(2, 2, radius=10.0)
    s = pack(t)
    assert isinstance(s.graph, Graph) and isinstance(s.data, Data)
    assert [f.name for f in dataclasses.fields(TissueState)] == ["graph", "data"]
    g = {f.name for f in dataclasses.fields(Graph)}
    d = {f.name for f in dataclasses.fields(Data)}
    assert not g & d
    assert {"pos", "chem", "wall_chem", "target_area", "cell_type", "he_base_length",
            "ref_area", "time", "step"} <= d
    assert {"he_node", "cell_mask", "wall_cells", "colour_nodes", "col_pair_u"} <= g
    assert s.capacity == s.graph.capacity
    # no tissue attribute is read through the pair: each read names its half
    with pytest.raises(AttributeError):
        _ = s.pos


def _bound(dilution=True):
    t = jl.hex_tissue(2, 2, radius=10.0)
    chem = Chemistry(Diffusion(D=(0.05,)), rd_dt=2.0, dilution=dilution)
    chem.initial_conditions(t)
    t.chem[:, 0] = np.arange(t.n_cells, dtype=float) + 1.0
    return t, chem


def test_chemistry_stage_is_pure_and_returns_new_data():
    t, chem = _bound()
    s = pack(t)
    before = jax.tree.map(np.array, s.data)
    new, sol, chem0 = chemistry_stage(chem.model, s.graph, s.data, {}, chem.cfg,
                                      jnp.asarray(2.0), None, True)
    assert bool(sol.ok) and isinstance(new, Data)
    # the input is untouched (a pure function), the output moved on by rd_dt
    for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(s.data)):
        np.testing.assert_array_equal(a, np.asarray(b))
    assert float(new.time) == float(s.data.time) + 2.0
    assert not np.array_equal(np.asarray(new.chem), np.asarray(s.data.chem))
    # the next reference is this solve's areas (and 0 in padding, as pack pads it)
    areas = np.asarray(cell_areas(s))
    live = np.asarray(s.graph.cell_mask)
    np.testing.assert_allclose(np.asarray(new.ref_area)[live], areas[live], rtol=0, atol=0)
    assert not np.asarray(new.ref_area)[~live].any()
    # the same through Chemistry.solve, which keeps no run state and leaves the graph alone
    s2, _ = chem.solve(s, 0, t)
    assert s2.graph is s.graph
    np.testing.assert_array_equal(np.asarray(s2.data.chem), np.asarray(new.chem))
    assert not any(k.startswith("_") for k in vars(chem))


def test_without_dilution_the_reference_is_not_needed_or_changed():
    t, chem = _bound(dilution=False)
    assert t.ref_area is None
    s = pack(t)
    assert np.isnan(np.asarray(s.data.ref_area)[: t.n_cells]).all()
    s2, _ = chem.solve(s, 0, t)
    np.testing.assert_array_equal(np.asarray(s2.data.ref_area), np.asarray(s.data.ref_area))
    unpack_into(s2.data, t)
    assert t.ref_area is None


def test_unset_reference_with_dilution_is_an_error():
    t, chem = _bound()
    t.ref_area = None  # as if never bound
    with pytest.raises(ChemistryError, match="step 4.*no dilution reference areas"):
        chem.solve(pack(t), 4, t)


def test_reference_areas_follow_the_tissue_through_unpack_and_divisions():
    t, chem = _bound()
    s2, _ = chem.solve(pack(t), 0, t)
    unpack_into(s2.data, t)
    np.testing.assert_array_equal(t.ref_area, np.asarray(s2.data.ref_area)[: t.n_cells])
    ref = t.ref_area.copy()
    r = divide_cell(t, 0, 1.0, 0.05)
    assert r is not None and t.n_cells == len(ref) + 1
    with pytest.raises(ValueError, match="dilution reference areas"):
        pack(t)  # divided without the split: refused, not padded
    split_reference_areas(t, [r])
    a = t.areas()
    # the parent's reference is shared in proportion to the two cells' areas
    assert t.ref_area[0] + t.ref_area[-1] == pytest.approx(ref[0], rel=1e-14)
    assert t.ref_area[0] / t.ref_area[-1] == pytest.approx(a[0] / a[-1], rel=1e-12)
    np.testing.assert_array_equal(t.ref_area[1:-1], ref[1:])
    with pytest.raises(ValueError, match="do not give the tissue's"):
        split_reference_areas(t, [r])
    assert pack(t).data.ref_area.shape[0] >= t.n_cells


def test_a_growth_step_without_topology_change_keeps_the_graph():
    """Relaxation, chemistry and housekeeping change only data: the graph's arrays are the same
    objects after a step in which nothing divided or yielded."""
    t, chem = _bound()
    sim = jl.Simulation(t, mechanics=jl.MechanicsOptions(criterion="fixed", max_sweeps=2),
                        topology=jl.TopologyOptions(division=False, yielding=False),
                        housekeeping=None, chemistry=chem)
    g0 = sim.state.graph
    sim.step()
    assert sim.n_packs == 1
    assert all(a is b for a, b in zip(jax.tree.leaves(g0), jax.tree.leaves(sim.state.graph)))
    np.testing.assert_array_equal(t.ref_area, np.asarray(sim.state.data.ref_area)[: t.n_cells])
