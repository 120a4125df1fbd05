"""The record of one growth step: what :meth:`jaxleaf.Simulation.step`, ``advance`` and ``run``
return per step, a row of ``summary.csv`` (before the scene adds the tissue's totals).

A typed, immutable :class:`StepRecord` (a ``NamedTuple``), so a reader sees the fields, their
types and units here instead of in the code that fills a dict. The dict keys stay available:
``rec["cells"]`` is ``rec.cells`` (the scene layer, notebooks and tests index by name), and
:meth:`StepRecord.as_dict` gives the summary row.
"""

from __future__ import annotations

from typing import NamedTuple


def _getitem(self, key):
    """``rec["cells"]`` as ``rec.cells`` (the dict records' keys); an int or slice indexes the
    tuple as usual."""
    if isinstance(key, str):
        if key not in self._fields:
            raise KeyError(key)
        return getattr(self, key)
    return tuple.__getitem__(self, key)


def _as_dict(self) -> dict:
    """``{field: value}`` in field order, without the fields that are ``None`` (no ODE counts
    without chemistry), e.g. a row of ``summary.csv``."""
    return {k: v for k, v in zip(self._fields, self) if v is not None}


def _from_dict(cls, d: dict):
    """The record of a step assembled as a dict (the engine fills a step's entries as its
    stages run); raises ``KeyError`` naming a missing field and ``TypeError`` for a key that is
    not a field, so nothing is dropped silently."""
    unknown = set(d) - set(cls._fields)
    if unknown:
        raise TypeError(f"step record: unknown entries {sorted(unknown)}; fields: "
                        f"{', '.join(cls._fields)}")
    missing = [k for k in cls._fields if k not in d and k not in cls._field_defaults]
    if missing:
        raise KeyError(f"step record: missing {', '.join(missing)}")
    return cls(**d)



class StepRecord(NamedTuple):
    """One growth step.

    Fields (units in brackets):

    - ``step``: the tissue's step count after this step (the first step of a run from step 0
      is 1);
    - ``time``: model time after the step [time units: the chemistry's ``rd_dt`` per step with
      chemistry, one per growth step without];
    - ``cells``, ``nodes``: live cells and nodes after the step's divisions and yielding;
    - ``divisions``: cells divided in this step;
    - ``energy``: the Hamiltonian after this step's relaxation [energy units of
      :class:`jaxleaf.MechParams`; 0 without mechanics];
    - ``sweeps``: Metropolis sweeps of the relaxation; ``proposals``: node moves proposed;
      ``accept_rate``: accepted / proposed (0 when none was proposed);
    - ``hit_cap``: the relaxation stopped at ``max_sweeps`` without meeting its criterion;
    - ``wall_s``: host wall-clock time of the step [s] (steps run in one device program share
      its time equally);
    - ``ode_steps``, ``ode_rejected``: accepted and rejected steps of the chemistry's ODE solve
      (``None`` without chemistry; left out of :meth:`as_dict` then).
    """

    step: int
    time: float
    cells: int
    nodes: int
    divisions: int
    energy: float
    sweeps: int
    proposals: int
    accept_rate: float
    hit_cap: bool
    wall_s: float
    ode_steps: int | None = None
    ode_rejected: int | None = None

    __getitem__ = _getitem
    as_dict = _as_dict
    from_dict = classmethod(_from_dict)


class BatchStepRecord(NamedTuple):
    """One growth step of one member of a :class:`jaxleaf.BatchSimulation`
    (``batch.records[m]``): :class:`StepRecord`'s fields that a batch records, same units.

    A batch measures no energy and no per-member wall time. ``sweeps``, ``proposals``,
    ``accept_rate`` and ``hit_cap`` are the relaxation's when the batch relaxes (every step);
    without mechanics only a call's first step carries them (0), the others ``None``.
    ``ode_steps`` and ``ode_rejected`` are the chemistry solve's, on the last step of a call
    (``None`` otherwise and without chemistry).
    """

    step: int
    time: float
    cells: int
    nodes: int
    divisions: int
    sweeps: int | None = None
    proposals: int | None = None
    accept_rate: float | None = None
    hit_cap: bool | None = None
    ode_steps: int | None = None
    ode_rejected: int | None = None

    __getitem__ = _getitem
    as_dict = _as_dict
    from_dict = classmethod(_from_dict)


__all__ = ["StepRecord", "BatchStepRecord"]
