"""The mechanics layer: node positions under the VirtualLeaf Hamiltonian, growth and topology.

- ``geometry``: cell and wall geometry over padded states;
- ``energy``: the Hamiltonian's terms (:class:`Hamiltonian`, :class:`MechParams`);
- ``metropolis``: checkerboard Metropolis sweeps and :func:`relax`;
- ``topology``: yielding and division on the host;
- ``growth``: housekeeping rules (:class:`ConstantGrowth`, :class:`Housekeeping`);
- ``loop``: the device growth loop (``grow_loop``); ``export_cache``: its stored
  ``jax.export`` programs;
- ``simulate``: :class:`Simulation`, the host side of a run; ``records``: :class:`StepRecord`,
  what a step returns;
- ``batch``: :class:`BatchSimulation` and ``integrate_batch`` (the chemistry imported on use);
  ``batch_device``: its stacked states, device mesh and batched kernels; ``batch_members``:
  member status and each member's host work; ``batch_chemistry``: a batch step's chemistry
  solve and ``integrate_batch``;
- ``equilibrium``: the polished minimum and its implicit gradients; ``shape``: shape observables.

The public names are re-exported by :mod:`jaxleaf`; this package imports nothing itself.
"""
