"""The window contract (``model.contract``) and what follows from it: the schema's window tables and column
names, WindowBatch's fields, defaults and validation, the mirror's field lists, docs/CONTRACTS.md's table."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from xtrack.model import contract
from xtrack.model.augment import MIRROR_CELLS, MIRROR_SLOTS, mirror
from xtrack.model.batch import TENSOR_FIELDS, WindowBatch
from xtrack.model.contract import BATCH, WINDOW, WindowArray
from xtrack.model.synthetic import highway_batch
from xtrack.pipeline import schema

#: what the window holds beside the model inputs (identifies it, or carries it back to source coordinates)
INDEX_ONLY = {"slot_track_id", "origin_xy", "rot_rad", "y_sign", "hist_frames", "fut_frames", "grid_track_id"}
#: (field, component index along the last axis or None = every value): what the mirror image negates —
#: local y of positions, headings, yaw rates and lane offsets, nothing else
NEGATED = {("hist_traj", 1), ("hist_kin", 1), ("fut_xy", 1), ("fut_kin", 1), ("fut_state", 1), ("init_state", 1),
           ("init_state", 3), ("hist_heading", None), ("hist_lane_offset", None), ("grid_hist", 1)}


def test_schema_tables_and_names_follow_the_contract():
    assert list(schema.WINDOW_ARRAYS) == [a.name for a in WINDOW if a.shape]  # the file's column order
    assert schema.WINDOW_ARRAYS[schema.GRID_HIST] == ("float32", (39, "T_h", 4))  # G resolved, as files store it
    assert schema.WINDOW_ARRAYS[schema.HIST_TRAJ] == ("float32", ("S", "T_h", 4))
    assert schema.WINDOW_ARRAYS[schema.ORIGIN_XY] == ("float64", (2,))
    assert schema.WINDOW_ARRAYS_OPTIONAL == {"fut_mask"}
    for a in WINDOW:  # every entry's column-name constant, in the contract and re-exported by the schema
        assert getattr(contract, a.name.upper()) == getattr(schema, a.name.upper()) == a.name
    numbers = {c.name: c for c in schema.WINDOW_SCALARS}
    for a in WINDOW:
        if not a.shape:
            assert numbers[a.name].dtype == schema.POLARS_DTYPES[a.dtype]
    assert [c.name for c in schema.WINDOW_SCALARS] == [
        "scenario_id", "recording_id", "track_id", "t0_frame", "maneuver", "maneuver_idx", "split", "rot_rad", "y_sign"]


def test_window_batch_fields_are_the_contract_model_inputs():
    assert {a.name for a in WINDOW if not a.model_input} == INDEX_ONLY
    names = [f.name for f in dataclasses.fields(WindowBatch)]
    assert names == [*TENSOR_FIELDS, "dt_s"] and TENSOR_FIELDS == tuple(a.field for a in BATCH)
    assert "maneuver" in TENSOR_FIELDS and "maneuver_idx" not in TENSOR_FIELDS  # the one renamed column
    assert len(TENSOR_FIELDS) == len(WINDOW) - len(INDEX_ONLY) == 18
    b = highway_batch(3)
    dims = contract.sizes(b.t_hist, b.t_fut)
    for a in BATCH:  # the loader's, synthetic and hand-built batches hold the contract's dtypes and shapes
        t = getattr(b, a.field)
        if t is not None:
            assert t.dtype == getattr(torch, a.dtype) and tuple(t.shape) == (3, *a.concrete(dims)), a.name


def test_left_out_fields_default_per_contract_and_validation_names_the_field():
    b = highway_batch(2)
    kept = {a.field: getattr(b, a.field) for a in BATCH if a.batch_default == contract.REQUIRED}
    bare = WindowBatch(**kept, dt_s=b.dt_s).validate()
    assert bare.fut_mask is None
    assert bare.grid_hist.shape == (2, 39, 16, 4) and bare.grid_mask.dtype == torch.bool
    assert bare.slot_size.shape == (2, 9, 2) and not bare.hist_lane_known.any() and not bare.hist_heading.any()
    for a in BATCH:
        t = getattr(b, a.field)
        if t is None:
            continue
        wrong = t.to(torch.float64 if a.dtype != "float64" else torch.float32)
        with pytest.raises(ValueError, match=f"^{a.field}: dtype"):
            dataclasses.replace(b, **{a.field: wrong}).validate()
        with pytest.raises(ValueError, match=f"^{a.field}: shape"):
            dataclasses.replace(b, **{a.field: t[..., :1] if t.dim() > 1 else t[:1]}).validate()
        if a.dtype.startswith("float"):
            bad = t.clone()
            bad.view(-1)[0] = float("nan")
            with pytest.raises(ValueError, match=f"^{a.field}: contains NaN"):
                dataclasses.replace(b, **{a.field: bad}).validate()


def _signs(b: WindowBatch, m: WindowBatch) -> set:
    """(field, component or None) that the mirror ``m`` of ``b`` negated, after undoing its permutations."""
    out = set()
    for a in BATCH:
        t, u = getattr(b, a.field), getattr(m, a.field)
        if t is None or not t.dtype.is_floating_point:
            continue
        t = t[:, list(MIRROR_SLOTS)] if a.per_slot else t[:, list(MIRROR_CELLS)] if a.per_cell else t
        if torch.equal(u, -t):
            out.add((a.field, None))
            continue
        assert a.components, a.field  # a whole array flips or none of it does
        for i in range(t.shape[-1]):
            if torch.equal(u[..., i], -t[..., i]):
                out.add((a.field, i))
            else:
                assert torch.equal(u[..., i], t[..., i]), (a.field, i)
    return out


def test_mirror_negates_exactly_the_lateral_components():
    b = highway_batch(6, seed=1)
    g = torch.Generator().manual_seed(0)
    for a in BATCH:  # every float value away from 0, so that a sign flip shows
        t = getattr(b, a.field)
        if t is not None and t.dtype.is_floating_point:
            setattr(b, a.field, 1.0 + torch.rand(t.shape, generator=g))
    m = mirror(b)
    assert _signs(b, m) == NEGATED
    declared = {(a.field, i) for a in BATCH if a.lateral for i in (a.lateral_index or (None,))}
    assert declared == NEGATED
    for a in BATCH:  # and twice is the identity
        t = getattr(b, a.field)
        assert t is None or torch.equal(getattr(mirror(m), a.field), t), a.field


def test_contract_entries_check_themselves():
    with pytest.raises(ValueError, match="2 components but a last axis of 3"):
        WindowArray("x", "float32", ("S", 3), ("m", "m"), "", ("a", "b"))
    with pytest.raises(ValueError, match="lateral"):
        WindowArray("x", "float32", ("S", 2), ("m", "m"), "", ("a", "b"), ("c",))
    assert contract.BY_NAME["init_state"].lateral_index == (1, 3)
    assert contract.BY_NAME["hist_heading"].lateral_index is None
    assert contract.BY_NAME["grid_mask"].per_cell and contract.BY_NAME["slot_track_id"].per_slot


def test_contracts_md_holds_the_generated_table():
    text = (Path(__file__).parents[1] / "docs" / "CONTRACTS.md").read_text()
    start = text.index("<!-- window-contract")
    body = text[text.index("\n", start) + 1:text.index("<!-- /window-contract -->")]
    assert body.strip() == contract.table(), "docs/CONTRACTS.md's window table: paste model.contract.table()"
