"""The checkpoint artifact's dataclass (``pipeline.checkpoint.Checkpoint``): the file holds the fields present,
in the fields' order, and loads back to the same checkpoint; absent fields are absent from the file."""

from __future__ import annotations

import torch

from xtrack.pipeline.checkpoint import SHIPPED_KEYS, Checkpoint, load_checkpoint, save_checkpoint


def _ck(**kw) -> Checkpoint:
    return Checkpoint(state_dict={"w": torch.arange(6.0).reshape(2, 3)}, config={"arch": "x"}, **kw)


def test_file_holds_the_present_fields_in_order_and_loads_back(tmp_path):
    ck = _ck(train_config={"model": "x"}, epoch=3, metrics=[{"epoch": 1}], best_val_ade=1.5, best_epoch=2,
             window={"rate_hz": 5.0, "t_hist": 16, "t_fut": 25, "slots": 9}, stop_reason="epochs")
    save_checkpoint(ck, tmp_path / "a.pt")
    raw = torch.load(tmp_path / "a.pt", weights_only=True)
    assert list(raw) == ["state_dict", "config", "train_config", "epoch", "metrics", "best_val_ade", "best_epoch",
                         "window", "stop_reason"]
    back = load_checkpoint(tmp_path / "a.pt")
    assert back.epoch == 3 and back.optimizer is None and back.window == ck.window and back.extra == {}
    assert torch.equal(back.state_dict["w"], ck.state_dict["w"])
    # a Mapping of the keys present: the file's dict
    assert list(back) == list(raw) and len(back) == 9 and "optimizer" not in back and back.get("rng") is None
    assert back["config"] == {"arch": "x"} and dict(back).keys() == raw.keys()
    # the shipped subset in the shipped files' order (stop_reason before window)
    save_checkpoint(back, tmp_path / "s.pt", SHIPPED_KEYS)
    assert list(torch.load(tmp_path / "s.pt", weights_only=True)) == [k for k in SHIPPED_KEYS if k in raw]


def test_unknown_keys_are_kept_and_written_back(tmp_path):
    torch.save({"state_dict": {}, "config": {"arch": "x"}, "note": "later"}, tmp_path / "n.pt")
    ck = load_checkpoint(tmp_path / "n.pt")
    assert ck.extra == {"note": "later"} and ck["note"] == "later" and list(ck) == ["state_dict", "config", "note"]
    save_checkpoint(ck, tmp_path / "m.pt")
    assert torch.load(tmp_path / "m.pt", weights_only=True) == {"state_dict": {}, "config": {"arch": "x"},
                                                                 "note": "later"}
